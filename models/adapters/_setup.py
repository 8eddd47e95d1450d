"""Set-up functions the adapters' ``from_local`` share: option values from a command line,
offline hubs, guarded ``torch.load``, the global Hydra instance, compiled extensions.

Each guards a way a real upstream model fails to load in one process:

- a command line gives every option as a string (``"false"`` is truthy, and a
  string of Hydra overrides would become a list of characters): :func:`coerce_options`
  converts the ones an adapter declares, :func:`parse_overrides` splits
  ``KEY=VALUE,KEY=VALUE``;
- ``HF_HUB_OFFLINE`` only works when set before ``huggingface_hub`` is imported:
  :func:`offline_hubs` sets it (and its ``transformers`` twin) and, where the
  library is already imported, switches its module-level constant too;
- torch >= 2.6 loads with ``weights_only=True`` by default, and RAM / GroundingDINO
  call ``torch.load`` without saying: :func:`guarded_torch_load` turns the unpickling
  refusal into a one-line error, and loads with ``weights_only=False`` only when the
  caller opted in (``trust_checkpoints=True``);
- Hydra has one global instance: :func:`hydra_on_config_module` clears whatever
  another library left (MapAnything leaves its own configs) and initialises it on
  the package's config module (SAM2's ``sam2``);
- JAX takes 75 % of GPU memory when it first touches the GPU: :func:`share_gpu_with_torch`
  sets ``XLA_PYTHON_CLIENT_PREALLOCATE=false`` while that is still possible, and
  warns when JAX already holds the GPU.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import pickle
import re
import sys
import warnings
from typing import Any, Dict, Iterable, Iterator, List, Mapping, Sequence

from models.errors import ModelSetupError

__all__ = [
    "coerce_options",
    "parse_bool",
    "offline_hubs",
    "guarded_torch_load",
    "hydra_on_config_module",
    "require_compiled_extension",
    "share_gpu_with_torch",
    "parse_overrides",
    "merge_overrides",
    "state_dict_summary",
]

_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}
#: Environment variables that keep Hugging Face libraries from reaching a hub.
OFFLINE_ENV = {"HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}


def parse_bool(value: Any, field: str) -> bool:
    """``True``/``False`` or a command-line spelling of one (``true``, ``0``, ``no``, ...)."""
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in _TRUE:
        return True
    if text in _FALSE:
        return False
    raise ModelSetupError(f"{field}: {value!r} is not a boolean; use true or false")


def _number(value: Any, field: str, kind: type) -> Any:
    if value is None or (isinstance(value, str) and value.strip().lower() in ("none", "null", "")):
        return None
    if isinstance(value, kind) and not isinstance(value, bool):
        return value
    try:
        return kind(str(value).strip())
    except ValueError:
        raise ModelSetupError(f"{field}: {value!r} is not {'an integer' if kind is int else 'a number'}") from None


def coerce_options(
    options: Mapping[str, Any],
    *,
    bools: Iterable[str] = (),
    ints: Iterable[str] = (),
    floats: Iterable[str] = (),
) -> Dict[str, Any]:
    """``options`` with the named entries converted from strings (others unchanged).

    ``ints`` / ``floats`` accept ``none`` for ``None``. A ``dtype`` entry given as a
    string (``float32`` / ``float64``) becomes the ``jax.numpy`` dtype.
    """
    out = dict(options)
    for name in bools:
        if name in out:
            out[name] = parse_bool(out[name], name)
    for names, kind in ((ints, int), (floats, float)):
        for name in names:
            if name in out:
                out[name] = _number(out[name], name, kind)
    if isinstance(out.get("dtype"), str):
        from jax import numpy as jnp

        if out["dtype"] not in ("float32", "float64"):
            raise ModelSetupError(f"dtype: {out['dtype']!r} is not float32 or float64")
        out["dtype"] = getattr(jnp, out["dtype"])
    return out


def offline_hubs() -> None:
    """Keep Hugging Face libraries offline, whether or not they are imported yet.

    Sets :data:`OFFLINE_ENV` (unless already set) and, for ``huggingface_hub`` /
    ``transformers`` modules already imported (they read the variables once, at
    import), their offline constants as well.
    """
    for key, value in OFFLINE_ENV.items():
        os.environ.setdefault(key, value)
    offline = parse_bool(os.environ["HF_HUB_OFFLINE"], "HF_HUB_OFFLINE")
    consts = sys.modules.get("huggingface_hub.constants")
    if consts is not None and hasattr(consts, "HF_HUB_OFFLINE"):
        consts.HF_HUB_OFFLINE = offline
    hub = sys.modules.get("transformers.utils.hub")  # transformers keeps its own copy
    if hub is not None and hasattr(hub, "_is_offline_mode"):
        hub._is_offline_mode = offline


@contextlib.contextmanager
def guarded_torch_load(torch: Any, field: str, path: Any, *, trust: bool) -> Iterator[None]:
    """Run upstream code that calls ``torch.load`` on the checkpoint ``path``.

    ``trust=False``: torch's default (``weights_only=True`` in torch >= 2.6); a file
    that needs full unpickling becomes a one-line :class:`ModelSetupError` that names
    ``field`` and the opt-in. ``trust=True``: ``torch.load`` calls that do not say
    ``weights_only`` get ``weights_only=False`` inside the block (arbitrary code in
    the file can run: only for files from the named source).
    """
    original = torch.load

    def load(*args: Any, **kwargs: Any) -> Any:
        kwargs.setdefault("weights_only", False)
        return original(*args, **kwargs)

    if trust:
        torch.load = load
    try:
        yield
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelSetupError(
            f"{field}: torch.load refused {path} with weights_only=True ({first}); if the file is "
            "the one from the source in the weights manifest, pass trust_checkpoints=True to load "
            "it with weights_only=False"
        ) from None
    finally:
        torch.load = original


def hydra_on_config_module(module: str, version_base: str = "1.2") -> None:
    """Clear the global Hydra instance and initialise it on ``module``'s configs."""
    try:
        from hydra import initialize_config_module
        from hydra.core.global_hydra import GlobalHydra
    except ImportError as exc:
        raise ModelSetupError(
            f"{module}: Python package `hydra` is not installed (needed to find {module}'s configs); "
            "install it with `pip install hydra-core`"
        ) from exc
    GlobalHydra.instance().clear()
    initialize_config_module(module, version_base=version_base)


def require_compiled_extension(module: str, device: Any, what: str, hint: str) -> None:
    """On CUDA, raise :class:`ModelSetupError` when the compiled ``module`` is absent."""
    if getattr(device, "type", str(device)) != "cuda":
        return
    try:
        found = importlib.util.find_spec(module) is not None
    except ImportError:
        found = False
    if not found:
        raise ModelSetupError(f"{what}: compiled extension `{module}` is missing, and it is needed on CUDA; {hint}")


_OVERRIDE = re.compile(r"^[+~]{0,2}[A-Za-z_][\w./@-]*(=.*)?$")
#: A comma that starts the next ``KEY=`` of a one-string override list.
_NEXT_KEY = re.compile(r",(?=\s*[+~]{0,2}[A-Za-z_][\w./@-]*=)")


def parse_overrides(value: Any) -> List[str]:
    """Hydra overrides from a list, a JSON list string or ``"KEY=VALUE,KEY=VALUE"``.

    In the one-string form a comma splits only where a new ``KEY=`` follows, so a
    value with commas (``x=[1,2]``) stays whole. Each item must look like
    ``KEY=VALUE`` (``+``/``++``/``~`` prefixes allowed; ``~KEY`` alone deletes).
    """
    if value is None:
        return []
    if isinstance(value, str):
        text = value.strip()
        if not text:
            return []
        if text.startswith("["):
            try:
                items = json.loads(text)
            except json.JSONDecodeError as exc:
                raise ModelSetupError(f"config_overrides: {value!r} is not a JSON list ({exc.msg})") from None
        else:
            items = _NEXT_KEY.split(text)
    elif isinstance(value, (list, tuple)):
        items = list(value)
    else:
        raise ModelSetupError(f"config_overrides: expected a list of KEY=VALUE strings, got {type(value).__name__}")
    out = []
    for i, item in enumerate(items):
        if not isinstance(item, str) or not _OVERRIDE.match(item.strip()):
            raise ModelSetupError(f"config_overrides[{i}]: {item!r} is not a Hydra override KEY=VALUE")
        if "=" not in item and not item.strip().startswith("~"):
            raise ModelSetupError(f"config_overrides[{i}]: {item!r} has no '='; write KEY=VALUE")
        out.append(item.strip())
    return out


def _override_key(item: str) -> str:
    return item.split("=", 1)[0].lstrip("+~")


def merge_overrides(defaults: Sequence[str], overrides: Sequence[str]) -> List[str]:
    """``defaults`` then ``overrides``; an override drops the default of the same key."""
    keys = {_override_key(o) for o in overrides}
    return [d for d in defaults if _override_key(d) not in keys] + list(overrides)


def state_dict_summary(message: str) -> str:
    """``N missing keys (e.g. a), M unexpected keys (e.g. b)`` of torch's load error."""
    parts = []
    for label in ("Missing", "Unexpected"):
        found = re.search(label + r" key\(s\) in state_dict: (.*?)\.\s*(\n|$)", message)
        if found:
            keys = re.findall(r'"([^"]+)"', found.group(1))
            parts.append(f"{len(keys)} {label.lower()} keys, e.g. {keys[0] if keys else '?'}")
    if parts:
        return "; ".join(parts)
    return message.strip().splitlines()[-1].strip() if message.strip() else "load_state_dict failed"


def share_gpu_with_torch() -> bool:
    """Keep JAX from preallocating GPU memory the torch models need.

    Sets ``XLA_PYTHON_CLIENT_PREALLOCATE=false`` unless the environment already says
    (a memory fraction, ``XLA_PYTHON_CLIENT_MEM_FRACTION``, counts too). Returns False,
    with a warning, when JAX's GPU backend was started before with preallocation on
    (the variable is read only then): set it before the first JAX operation.
    """
    if "XLA_PYTHON_CLIENT_MEM_FRACTION" not in os.environ:
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    if "jax" not in sys.modules:
        return True
    try:
        from jax._src import xla_bridge

        started = xla_bridge.backends_are_initialized()
        on_gpu = started and any(d.platform == "gpu" for d in sys.modules["jax"].devices())
    except Exception:  # noqa: BLE001 - a private JAX API; without it nothing can be told
        return True
    if on_gpu and os.environ.get("XLA_PYTHON_CLIENT_PREALLOCATE", "true").lower() != "false":
        warnings.warn(
            "JAX started on the GPU with memory preallocation on (75 % of the GPU); set "
            "XLA_PYTHON_CLIENT_PREALLOCATE=false before the first JAX operation of the process",
            stacklevel=2,
        )
        return False
    return True
