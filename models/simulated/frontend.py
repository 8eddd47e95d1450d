"""The three simulated models over one ground-truth source."""

from __future__ import annotations

from dataclasses import dataclass

from lexisg_jax.errors import LexisgError
from lexisg_jax.synthetic.groundtruth import GroundTruthSource

from .cues import SimulatedCueEncoder
from .frames import _FrameIndex
from .noise import SimulatedNoise
from .reconstructor import SimulatedReconstructor
from .segmenter import SimulatedSegmenter


@dataclass(frozen=True)
class SimulatedFrontEnd:
    """The three simulated models over one source (sharing the image index)."""

    reconstructor: SimulatedReconstructor
    cue_encoder: SimulatedCueEncoder
    segmenter: SimulatedSegmenter
    simulated: bool = True


def make_simulated_frontend(source: GroundTruthSource, noise: SimulatedNoise = SimulatedNoise()) -> SimulatedFrontEnd:
    """Simulated reconstructor, cue encoder and segmenter for ``source``."""
    if not isinstance(source, GroundTruthSource):
        raise LexisgError("source: expected a GroundTruthSource (SyntheticSequence or Dataset)")
    index = _FrameIndex(source)
    return SimulatedFrontEnd(
        SimulatedReconstructor(source, noise, index),
        SimulatedCueEncoder(source, noise, index),
        SimulatedSegmenter(source, noise, index),
    )
