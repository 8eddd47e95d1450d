"""A *simulated* front end: feed-forward-model-like outputs derived from ground truth.

Nothing here is a learned model. Each class reads the ground truth of a
:class:`~lexisg_jax.synthetic.groundtruth.GroundTruthSource` (an in-memory
:class:`~lexisg_jax.synthetic.sequence.SyntheticSequence` or an on-disk
:class:`~lexisg_jax.io.dataset.Dataset`) and corrupts it with configurable noise that
mimics the error structure of the models the paper uses (MapAnything for
reconstruction, dino.txt for transition cues, RAM + Grounding DINO + SAM2 for
objects). Every class is named ``Simulated...``, has ``simulated = True`` and a
``describe()`` that says so, so a simulated result is never mistaken for a model's.

The classes implement the protocols of :mod:`lexisg_jax.protocols`:

* :class:`SimulatedReconstructor` (``Reconstructor``): ``reconstruct(images,
  frame_ids)`` and ``relative_pose(images_p, images_q)``;
* :class:`SimulatedCueEncoder` (``CueEncoder``);
* :class:`SimulatedSegmenter` (``ObjectSegmenter``).

Frames are identified by their ids where the protocol passes them; where it passes
only images (``relative_pose``, ``encode_images``) the image is matched to a frame
of the source by the hash of its uint8 pixels (float input is rounded back to
uint8), searching forward from the last frame matched, so a streaming caller costs
one hash per image. Images that are not frames of the source raise
:class:`~lexisg_jax.errors.LexisgError`.

Randomness is a pure function of ``SimulatedNoise.seed`` and the frame ids of a call
(``numpy.random.default_rng``), so the same call gives the same answer.

Noise model and defaults (:class:`SimulatedNoise`)
-------------------------------------------------
Reconstruction of a batch anchored at its first frame ``0``:

* *scale*: one factor ``s = exp(N(0, scale_log_std^2))`` per batch multiplies every
  translation and depth (metric models are off by a few to ~10 % in scale;
  default ``0.1``);
* *pose drift*: frame ``f`` at ground-truth distance ``d_f`` from the anchor gets a
  rotation error ``Exp(w)``, ``w ~ N(0, (rotation_drift * d_f)^2 I)`` (radians from
  degrees per metre; default 0.5 deg/m) and a translation error
  ``N(0, (translation_drift * d_f)^2 I)`` (default 0.01 = 1 cm per metre): errors
  grow with the distance from the anchor, as a batch model's do; the anchor is exact;
* *depth*: multiplicative log-normal noise ``exp(N(0, depth_log_std^2))`` (default
  0.02, ~2 %), and with probability ``depth_outlier_prob`` (default 1 %) a gross
  outlier ``exp(N(0, depth_outlier_log_std^2))`` (default 0.5); the confidence map is
  ``1 + 9 exp(-|e| / (3 depth_log_std))`` in the error ``e`` of the log depth (1..10,
  MapAnything-like range; high where the depth is good), and 0 where there is no
  depth;
* *failure*: with probability ``failure_prob`` (default 0.02, rare like the paper's
  "X" rows) the whole batch fails: every pose but the anchor, the depth, the points
  are NaN (the protocol's way to report a failed call).

Pairs (``relative_pose``): ``T_pq`` metric up to a pair scale
``exp(N(0, pair_scale_log_std^2))`` (0.05), rotation noise ``pair_rotation_std``
(1 deg), translation noise ``pair_translation_std`` (3 cm); a pair fails
(``valid = False``, NaN) with ``pair_failure_prob`` (0.05) or when the cameras are
more than ``pair_max_angle`` (120 deg) apart in viewing direction. The log-scale of
``T_pq`` is 0: two images carry no room scale.

Cues (``encode_images`` / ``encode_text``): ``D = feature_dim`` (128). Every prompt
maps to a *concept* (``"doorway"``, ``"a door"``, ``"doorways"`` -> door;
``"hallway"``, ``"corridor"`` -> corridor; object class names and plurals -> the
class; any other text -> itself), and each concept to a fixed random unit vector
(hash of the concept and the seed). An image's feature is computed from its
pixels: ``image_weight * unit(P s(image)) + cue_weight * v(door) [door detected] +
cue_weight * v(corridor) [corridor detected] + feature_noise * N(0, I / D)``,
normalised, where ``s`` is :func:`image_statistics` (colour and gradient
statistics of a thumbnail) and ``P`` a fixed random projection. The door /
corridor detector fires when the frame's instance render shows at least the
sequence's threshold of door (frame or another room through a door) / corridor
pixels; a cue in view is missed with ``cue_miss_prob`` (0.05), one not in view is
a false alarm with ``cue_false_positive_prob`` (0.03). Nothing here reads the room
id, the heading or the pose: frames look alike when their pixels do, so similar
rooms alias (loop-closure candidates can be wrong and must be verified).

What the simulated front end takes from ground truth: depth, poses and instance
masks to simulate reconstruction, pair poses and segmentation with noise, and the
rendered door / corridor pixel fractions for the cue detector; cue features,
loop-closure candidates and merge verification never see room ids, headings or
poses.

Objects (``segment``): masks are the ground-truth instance masks of the object
instances (not walls, floors, ceilings, door frames) with at least
``seg_min_pixels`` pixels; each object is missed in a frame with ``seg_miss_prob``
(0.1) and gets a wrong label (another object class) with ``seg_label_noise`` (0.1,
fixed per object); features are ``v(label) + seg_feature_noise * N(0, I / D)``
normalised; track ids are the tracker's own numbering (first seen, first numbered),
not the ground-truth instance ids.
"""


from .cues import SimulatedCueEncoder, concept_vector, image_statistics, prompt_concept
from .frontend import SimulatedFrontEnd, make_simulated_frontend
from .noise import GROUND_TRUTH_USE, SimulatedNoise
from .reconstructor import SimulatedReconstructor, SimulationRecord
from .segmenter import SimulatedSegmenter

__all__ = [
    "GROUND_TRUTH_USE",
    "SimulatedCueEncoder",
    "SimulatedFrontEnd",
    "SimulatedNoise",
    "SimulatedReconstructor",
    "SimulatedSegmenter",
    "SimulationRecord",
    "concept_vector",
    "image_statistics",
    "make_simulated_frontend",
    "prompt_concept",
]
