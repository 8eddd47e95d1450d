"""Stand-in for the ``sam2`` package (facebookresearch/sam2).

As upstream, importing the package initialises the global Hydra instance on the
package's own configs (``initialize_config_module("sam2", version_base="1.2")``),
but only when no Hydra instance is initialised yet: after another library has left
Hydra initialised on its own config folder, ``build_sam2_video_predictor`` cannot
find ``configs/sam2.1/...`` and raises ``MissingConfigException``.
"""

from hydra import initialize_config_module
from hydra.core.global_hydra import GlobalHydra


def _initialise_once() -> None:
    if GlobalHydra.instance().is_initialized():
        return
    initialize_config_module("sam2", version_base="1.2")


_initialise_once()
