"""Loading the front ends the way upstream ships them, against faithful stand-ins.

The stand-ins (``tests/upstream_standins``) keep upstream's signatures, output shapes
and tuples, and use the real Hydra the way upstream does, so the global Hydra state
of one process (MapAnything, then SAM2) is the real one. Each of the four loading
bugs has a test here that failed with the adapters before the fix:

1. MapAnything offline loading (``model_str`` ``???`` without upstream's overrides;
   string overrides; non-strict loading);
2. ``metric_scaling_factor`` of shape ``(B, 1)``;
3. SAM2 built after MapAnything (global Hydra left on map-anything's configs);
4. DINOv2's dino.txt entry (refused with one line).
"""

from __future__ import annotations

import argparse
import pickle

import numpy as onp
import pytest
from jax import numpy as jnp

torch = pytest.importorskip("torch", reason="torch is the models extra: pip install torch==2.13.0")
pytest.importorskip("hydra", reason="hydra-core is in the test extra (the upstream stand-ins use it)")

import upstream_standins as standins  # noqa: E402
from models.adapters.dinotxt import HUB_ENTRY, DinoTxtEncoder  # noqa: E402
from models.adapters.mapanything import MapAnythingReconstructor  # noqa: E402
from models.adapters.segmenter import GroundedSam2Segmenter  # noqa: E402
from models.errors import ModelSetupError  # noqa: E402
from upstream_standins.scene import ROOM_POSES, images  # noqa: E402


@pytest.fixture
def upstream():
    with standins.installed() as site:
        yield site


@pytest.fixture
def ma_checkpoint(tmp_path):
    return standins.write_mapanything_checkpoint(tmp_path / "model.pth", scale=1.7)


def _build_mapanything(ckpt, **kw):
    return MapAnythingReconstructor.from_local(
        standins.MAP_ANYTHING_CONFIG, ckpt, device="cpu", dtype=jnp.float64, buckets=((56, 42),),
        dinov2_repo=standins.DINOV2_CLONE, **kw
    )


def _upstream_mapanything(ckpt):
    """MapAnything set up directly with upstream's offline loader (leaves Hydra on its configs)."""
    from mapanything.utils.hf_utils.hf_helpers import initialize_mapanything_local

    overrides = ["machine=aws", "model=mapanything", "model/task=images_only", "model.encoder.uses_torch_hub=false"]
    local = {"path": str(standins.MAP_ANYTHING_CONFIG), "checkpoint_path": str(ckpt), "config_overrides": overrides}
    with standins.local_dinov2_hub():
        return initialize_mapanything_local(local, "cpu")


def _segmenter_files(tmp_path, *, ram_extra=None):
    from ram.models import RAMPlus
    from sam2.sam2_video_predictor import SAM2VideoPredictor

    ram = {"model": RAMPlus().state_dict()}
    if ram_extra is not None:
        ram["args"] = ram_extra
    torch.save(ram, tmp_path / "ram.pth")
    torch.save({"model": {"backbone.weight": torch.eye(3), "backbone.bias": torch.zeros(3)}}, tmp_path / "gd.pth")
    (tmp_path / "GroundingDINO_SwinT_OGC.py").write_text("batch_size = 1\n")
    torch.save({"model": SAM2VideoPredictor().state_dict()}, tmp_path / "sam.pt")
    return dict(
        ram_checkpoint=tmp_path / "ram.pth", groundingdino_config=tmp_path / "GroundingDINO_SwinT_OGC.py",
        groundingdino_checkpoint=tmp_path / "gd.pth", sam2_checkpoint=tmp_path / "sam.pt", device="cpu",
        sam2_config="configs/sam2.1/sam2.1_hiera_l.yaml",
    )


# --- 1. MapAnything offline loading -------------------------------------------------


def test_stand_in_reproduces_upstream_failure_without_the_offline_overrides(upstream, ma_checkpoint):
    """Upstream with an empty override list: model_str is ``???`` in the Hydra config."""
    from mapanything.utils.hf_utils.hf_helpers import initialize_mapanything_local
    from omegaconf.errors import MissingMandatoryValue

    local = {"path": str(standins.MAP_ANYTHING_CONFIG), "checkpoint_path": str(ma_checkpoint),
             "config_overrides": [], "model_str": "mapanything"}
    with pytest.raises(MissingMandatoryValue, match="model_str"):
        initialize_mapanything_local(local, "cpu")


def test_mapanything_from_local_uses_upstream_offline_defaults(upstream, ma_checkpoint):
    rec_model = _build_mapanything(ma_checkpoint)
    model = rec_model.model
    assert model.encoder_config["uses_torch_hub"] is False  # model.encoder.uses_torch_hub=false
    assert model.encoder_config["name"] == "dinov2_giant_24_layers"  # model=mapanything
    assert model.geometric_input_config["overall_prob"] == 0  # model/task=images_only
    model.scenes = [list(ROOM_POSES)]
    rec, info = rec_model.reconstruct_with_info(jnp.asarray(images(3, 42, 56)), jnp.arange(3))
    # The checkpoint's scale (1.7), not the stand-in's random initialisation (10..20).
    assert float(info["metric_scaling_factor"]) == pytest.approx(1.7)
    onp.testing.assert_allclose(onp.asarray(rec.poses.as_matrix()), ROOM_POSES, atol=1e-6)


def test_mapanything_string_overrides_are_key_value_items(upstream, ma_checkpoint):
    from models.adapters.mapanything import LOCAL_OVERRIDES, merge_overrides, parse_overrides

    assert parse_overrides("model.encoder.uses_torch_hub=true,+extra.values=[1,2],machine=aws") == [
        "model.encoder.uses_torch_hub=true", "+extra.values=[1,2]", "machine=aws"]
    assert parse_overrides('["a=1", "b=2"]') == ["a=1", "b=2"]
    assert merge_overrides(LOCAL_OVERRIDES, ["model.encoder.uses_torch_hub=true"]) == [
        "machine=aws", "model=mapanything", "model/task=images_only", "model.encoder.uses_torch_hub=true"]
    with pytest.raises(ModelSetupError, match=r"config_overrides\[0\]: 'oops' has no '='"):
        parse_overrides("oops")


def test_mapanything_string_override_reaches_hydra(upstream, ma_checkpoint):
    model = _build_mapanything(ma_checkpoint, config_overrides="model.encoder.uses_torch_hub=true").model
    assert model.encoder_config["uses_torch_hub"] is True


def test_mapanything_checkpoint_that_does_not_fit_is_a_one_line_error(upstream, tmp_path):
    bad = standins.write_mapanything_checkpoint(tmp_path / "model.pth", extra_key=True)
    with pytest.raises(ModelSetupError) as err:
        _build_mapanything(bad)
    msg = str(err.value)
    assert str(bad) in msg and "1 missing keys, e.g. encoder.proj.weight" in msg and "\n" not in msg
    # strict=false (a command-line string) keeps upstream's behaviour: random weights stay.
    model = _build_mapanything(bad, strict="false").model
    saved = torch.load(bad)["model"]["encoder.proj.renamed_weight"]
    assert not torch.equal(model.encoder.proj.weight.detach(), saved)


def test_mapanything_hydra_failure_is_one_line(upstream, ma_checkpoint):
    with pytest.raises(ModelSetupError) as err:
        _build_mapanything(ma_checkpoint, config_overrides="model=no_such_model")
    assert "does not compose" in str(err.value) and "\n" not in str(err.value)


def test_cli_reconstructor_opts_reach_the_adapter_parsed(upstream, ma_checkpoint, monkeypatch):
    """``lexisg run --reconstructor mapanything --reconstructor-opt ...``: every value arrives
    as a string; the adapter turns them into overrides, booleans and integers."""
    from lexisg_jax import cli, plugins

    monkeypatch.setattr(plugins, "front_end_entry_points", lambda: {"mapanything": None, "simulated": None})
    monkeypatch.setattr(plugins, "load_front_end_entry", lambda name: MapAnythingReconstructor)
    pairs = [f"hydra_config={standins.MAP_ANYTHING_CONFIG}", f"checkpoint={ma_checkpoint}", "device=cpu",
             f"dinov2_repo={standins.DINOV2_CLONE}",
             "config_overrides=model.encoder.uses_torch_hub=true,machine=aws", "metric=false",
             "point_stride=4", "minibatch_size=2", "verify_checksum=false"]
    rec = cli._model_front_end("mapanything", "reconstructor", cli._opts(pairs, "--reconstructor-opt"))
    assert rec.model.encoder_config["uses_torch_hub"] is True
    assert rec.metric is False and rec.point_stride == 4 and rec.options.minibatch_size == 2
    with pytest.raises(ModelSetupError, match="metric: 'maybe' is not a boolean"):
        cli._model_front_end("mapanything", "reconstructor", cli._opts(pairs[:4] + ["metric=maybe"], "x"))


# --- 2. metric scale ----------------------------------------------------------------


def test_metric_scale_of_shape_b_1_divides_out_in_pairs_and_is_a_scalar(upstream):
    scenes = [[ROOM_POSES[0], ROOM_POSES[1]], [ROOM_POSES[0], ROOM_POSES[2]]]
    fake = standins.mapanything_model(scenes, scale=2.0)
    out = fake.infer([{"img": torch.zeros(2, 3, 42, 56), "data_norm_type": ["dinov2"]}])
    assert tuple(out[0]["metric_scaling_factor"].shape) == (2, 1)  # as upstream's scale head
    model = MapAnythingReconstructor(fake, dtype=jnp.float64, buckets=((56, 42),), metric=False)
    imgs = jnp.asarray(images(2, 42, 56))
    est = model.relative_pose(imgs, imgs)
    for m, (p, q) in enumerate(scenes):
        expect = onp.linalg.inv(p) @ q
        expect[:3, 3] /= 2.0
        onp.testing.assert_allclose(onp.asarray(est.T_pq.as_matrix()[m]), expect, atol=1e-6)
    fake.scenes = [list(ROOM_POSES)]
    _, info = model.reconstruct_with_info(jnp.asarray(images(3, 42, 56)), jnp.arange(3))
    assert info["metric_scaling_factor"].shape == () and float(info["metric_scaling_factor"]) == 2.0


# --- 3. SAM2 after MapAnything in one process ---------------------------------------


def test_stand_in_reproduces_sam2_failure_after_mapanything(upstream, ma_checkpoint, tmp_path):
    from hydra.errors import MissingConfigException

    _upstream_mapanything(ma_checkpoint)
    from sam2.build_sam import build_sam2_video_predictor

    files = _segmenter_files(tmp_path)
    with pytest.raises(MissingConfigException):
        build_sam2_video_predictor("configs/sam2.1/sam2.1_hiera_l.yaml", str(files["sam2_checkpoint"]), device="cpu")


def test_segmenter_builds_after_mapanything_in_one_process(upstream, ma_checkpoint, tmp_path):
    from hydra.core.global_hydra import GlobalHydra

    recon = MapAnythingReconstructor(_upstream_mapanything(ma_checkpoint), buckets=((56, 42),))
    files = _segmenter_files(tmp_path)
    seg = GroundedSam2Segmenter.from_local(**files)
    assert GlobalHydra.instance().is_initialized()
    assert seg.tracker.fill_hole_area == 8  # upstream's post-processing overrides reached it
    out = seg.segment(jnp.asarray(images(3, 60, 80)), jnp.arange(3))
    assert out.labels == ("chair", "table") and out.masks.shape == (3, 60, 80)
    assert set(onp.unique(onp.asarray(out.masks))) == {0, 1, 2}
    # ... and MapAnything still reconstructs after SAM2 took Hydra over.
    rec = recon.reconstruct(jnp.asarray(images(3, 42, 56)), jnp.arange(3))
    assert rec.is_finite()


# --- 4. dino.txt -------------------------------------------------------------------


def _dinotxt_files(tmp_path):
    for name in ("head.pth", "backbone.pth", "bpe_simple_vocab_16e6.txt.gz"):
        (tmp_path / name).write_bytes(b"x")
    return tmp_path / "head.pth", tmp_path / "backbone.pth", tmp_path / "bpe_simple_vocab_16e6.txt.gz"


def test_dinov2_dinotxt_is_refused_in_one_line(tmp_path):
    from upstream_standins.dinotxt import DinoV2DinoTxt, Tokenizer

    head, bb, bpe = _dinotxt_files(tmp_path)
    with pytest.raises(ModelSetupError) as err:
        DinoTxtEncoder.from_local(standins.DINOV3_CLONE, head, bb, bpe, device="cpu", verify_checksum=False,
                                  hub_entry="dinov2_vitl14_reg4_dinotxt_tet1280d20h24l")
    msg = str(err.value)
    assert "DINOv2" in msg and HUB_ENTRY in msg and "get_visual_class_and_patch_tokens" in msg and "\n" not in msg
    with pytest.raises(ModelSetupError, match="DINOv2's dino.txt"):
        DinoTxtEncoder(DinoV2DinoTxt(), Tokenizer(), device="cpu")


def test_dinotxt_from_local_clone_and_upstream_three_tuple(tmp_path):
    head, bb, bpe = _dinotxt_files(tmp_path)
    enc = DinoTxtEncoder.from_local(standins.DINOV3_CLONE, head, bb, bpe, device="cpu", image_size="32",
                                    verify_checksum=False,
                                    dtype=jnp.float64)
    assert enc.image_size == 32
    imgs = images(1, 32, 32)
    patches = onp.asarray(enc.encode_patches(jnp.asarray(imgs)))
    # The head's tokens (the stand-in's pooled image), not the backbone's (all -1).
    from models.adapters import _common as C

    norm = (imgs - onp.array(C.IMAGENET_MEAN)) / onp.array(C.IMAGENET_STD)
    onp.testing.assert_allclose(patches[0, 1, 0, :3], norm[0, 16:, :16].mean(axis=(0, 1)), atol=1e-6)

    class FourTuple(type(enc.model)):
        def encode_image_with_patch_tokens(self, image, normalize=False):
            return (*super().encode_image_with_patch_tokens(image, normalize), None)

    from models.errors import UpstreamOutputError

    with pytest.raises(UpstreamOutputError, match="expected the 3-tuple"):
        DinoTxtEncoder(FourTuple(), enc.tokenizer, image_size=32).encode_patches(jnp.asarray(imgs))


# --- process hygiene -------------------------------------------------------------------


@pytest.fixture
def _setup():
    from models.adapters import _setup

    return _setup


def test_torch_load_refusal_is_one_line_and_trust_is_an_opt_in(upstream, tmp_path):
    files = _segmenter_files(tmp_path, ram_extra=argparse.Namespace(lr=0.1))
    with pytest.raises(ModelSetupError) as err:
        GroundedSam2Segmenter.from_local(**files)
    msg = str(err.value)
    assert msg.startswith("ram_checkpoint: torch.load refused") and "trust_checkpoints=True" in msg
    assert "\n" not in msg
    seg = GroundedSam2Segmenter.from_local(**files, trust_checkpoints="true")
    assert hasattr(seg.tagger, "generate_tag")
    assert torch.load.__module__ == "torch.serialization"  # the patch is undone


def test_guarded_torch_load_passes_other_errors_and_restores_torch_load(_setup, tmp_path):
    with pytest.raises(ValueError):
        with _setup.guarded_torch_load(torch, "x", tmp_path, trust=True):
            raise ValueError("unrelated")
    assert torch.load.__module__ == "torch.serialization"
    with pytest.raises(ModelSetupError, match="x: torch.load refused"):
        with _setup.guarded_torch_load(torch, "x", tmp_path, trust=False):
            raise pickle.UnpicklingError("Weights only load failed.\nmore")


def test_groundingdino_without_compiled_ops_is_refused_on_cuda(_setup, upstream):
    with pytest.raises(ModelSetupError) as err:
        _setup.require_compiled_extension("groundingdino._C", torch.device("cuda"), "GroundingDINO", "reinstall")
    assert "groundingdino._C" in str(err.value) and "\n" not in str(err.value)
    _setup.require_compiled_extension("groundingdino._C", torch.device("cpu"), "GroundingDINO", "reinstall")


def test_offline_hubs_sets_variables_and_an_imported_constant(_setup, monkeypatch):
    import sys
    import types

    for key in _setup.OFFLINE_ENV:
        monkeypatch.delenv(key, raising=False)
    consts = types.SimpleNamespace(HF_HUB_OFFLINE=False)
    hub = types.SimpleNamespace(_is_offline_mode=False)
    monkeypatch.setitem(sys.modules, "huggingface_hub.constants", consts)
    monkeypatch.setitem(sys.modules, "transformers.utils.hub", hub)
    _setup.offline_hubs()
    import os

    assert os.environ["HF_HUB_OFFLINE"] == "1" and os.environ["TRANSFORMERS_OFFLINE"] == "1"
    assert consts.HF_HUB_OFFLINE is True and hub._is_offline_mode is True


def test_coerce_options_converts_command_line_strings(_setup):
    got = _setup.coerce_options({"a": "False", "n": "3", "x": "0.5", "m": "none", "dtype": "float64", "s": "s"},
                                bools=("a",), ints=("n", "m"), floats=("x",))
    assert got == {"a": False, "n": 3, "x": 0.5, "m": None, "dtype": jnp.float64, "s": "s"}
    with pytest.raises(ModelSetupError, match="n: 'three' is not an integer"):
        _setup.coerce_options({"n": "three"}, ints=("n",))


# --- the smoke script -----------------------------------------------------------------


def _smoke():
    import importlib
    import sys

    sys.path.insert(0, str(standins.HERE.parents[1] / "scripts"))
    try:
        return importlib.import_module("gpu_smoke")
    finally:
        sys.path.pop(0)


def test_gpu_smoke_report_on_cpu_with_stand_ins(tmp_path):
    """Every front end with a stand-in is built in one process in the mapper's order
    (MapAnything, then dino.txt, then RAM++ / GroundingDINO / SAM2), run on a few frames,
    then a short ``lexisg run`` maps frames with them; the JSON report says so."""
    import json

    report = tmp_path / "smoke.json"
    assert _smoke().main(["--standins", "--report", str(report), "--frames", "2", "--run-frames", "8"]) == 0
    got = json.loads(report.read_text())
    assert got["mode"] == "standins" and got["device"] == "cpu"
    assert got["order"] == ["mapanything", "vggt", "dinotxt", "openclip", "grounded-sam2"]
    models = got["models"]
    assert {n: m["status"] for n, m in models.items()} == {
        "mapanything": "ok", "vggt": "skipped", "dinotxt": "ok", "openclip": "skipped", "grounded-sam2": "ok"}
    assert models["mapanything"]["outputs"]["depth"] == [2, 392, 518]  # the 518 bucket of 160x120
    assert models["mapanything"]["outputs"]["finite"] and models["mapanything"]["outputs"]["pair_valid"]
    assert models["dinotxt"]["outputs"]["image_features"] == [2, 2048]
    assert models["grounded-sam2"]["outputs"]["labels"] == ["chair", "table"]
    assert models["vggt"]["reason"] == "no stand-in of this package in the test suite"
    assert all(m["peak_gpu_gib"] is None for m in models.values() if m["status"] == "ok")
    assert got["bridge"]["cuda"] == {"zero_copy": None, "reason": "no CUDA device"}
    assert got["bridge"]["cpu"]["zero_copy"] in (True, False)
    run = got["run"]
    assert run["status"] == "ok" and run["exit_code"] == 0, run
    assert run["front_ends"] == {"reconstructor": "mapanything", "cues": "dinotxt", "segmenter": "grounded-sam2"}
    assert "scene_graph" in run["outputs"]


def test_gpu_smoke_without_cuda_skips_real_models_with_the_reason(tmp_path, monkeypatch):
    import json

    smoke = _smoke()
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    report = tmp_path / "smoke.json"
    assert smoke.main(["--report", str(report), "--no-run"]) == 0
    got = json.loads(report.read_text())
    assert {m["status"] for m in got["models"].values()} == {"skipped"}
    assert got["models"]["mapanything"]["reason"].startswith("no CUDA device")
    # With CUDA, each model without its files says which file is missing.
    args = smoke.argparse.Namespace(weights=str(tmp_path), mapanything_repo=None, mapanything_weights="mapanything",
                                    dinov2_repo=None, dinov3_repo=None)
    opts = smoke.real_options(args, "cuda")
    assert opts["vggt"] == f"no file at {tmp_path / 'vggt' / 'model.pt'}"
    assert opts["grounded-sam2"] == f"no file at {tmp_path / 'ram' / 'ram_plus_swin_large_14m.pth'}"


def test_share_gpu_with_torch_turns_preallocation_off_before_jax_starts():
    import subprocess
    import sys

    code = ("import os; os.environ.pop('XLA_PYTHON_CLIENT_PREALLOCATE', None); "
            "from models.adapters._setup import share_gpu_with_torch; ok = share_gpu_with_torch(); "
            "print(ok, os.environ['XLA_PYTHON_CLIENT_PREALLOCATE'])")
    out = subprocess.run([sys.executable, "-c", code], cwd=standins.HERE.parents[1], capture_output=True, text=True,
                         check=True)
    assert out.stdout.split() == ["True", "false"]
