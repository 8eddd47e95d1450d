"""Typed protocols through which front-end models feed the back end (paper III.C-III.F).

Three roles, each a :class:`typing.Protocol` (``runtime_checkable``, so
``isinstance(model, Reconstructor)`` checks that the methods exist):

* :class:`Reconstructor` -- a feed-forward reconstruction model (MapAnything, VGGT,
  or the simulated front end). ``reconstruct`` turns one room batch into a
  :class:`RoomReconstruction`; ``relative_pose`` estimates the relative Sim(3) of
  image pairs as a :class:`PairEstimate` (used for transition edges, eq. 2).
* :class:`CueEncoder` -- an image/text embedding model (dino.txt, OpenCLIP) whose
  image and text embeddings live in one space (compared by cosine similarity).
* :class:`ObjectSegmenter` -- open-vocabulary detection + tracking that returns
  :class:`InstanceMasks` for a room batch.

A reconstructor may also be a :class:`TurnEstimator` (``relative_rotation``: the turn
between two frames it could not place), which the mapper uses across unregistered
frames between consecutive rooms.

Arrays that cross these protocols are JAX arrays (torch models convert with DLPack,
``jax.dlpack.from_dlpack``). Nothing in this module imports torch.

Images
------
A batch of images is a JAX array ``(F, H, W, 3)``, RGB, either ``uint8`` in
``[0, 255]`` or floating point in ``[0, 1]``; :func:`check_images` validates one and
returns it as floating point in ``[0, 1]``. ``frame_ids`` are the stream indices of
the images, ``(F,)`` integers, non-negative and unique.

Conventions
-----------
OpenCV camera axes (x right, y down, z forward). A pose ``T_rc`` is
camera-to-room: ``T_rc.apply(p_cam)`` is the point in the room frame. The room frame
of a :class:`RoomReconstruction` is the camera frame of the batch's first image, so
``poses[0]`` is the identity (see :meth:`RoomReconstruction.reanchored` for a model
that anchors elsewhere). ``depth`` is z-depth in camera units; a room point is
``poses[f].apply(depth * K^-1 [u, v, 1])``.

Validation
----------
Every result dataclass checks, when it is constructed from concrete arrays outside
``jit``, the shapes of all fields against each other, dtypes, integer ranges
(frame indices, instance ids) and that ``poses[0]`` is the identity; a violation
raises :class:`~lexisg_jax.errors.LexisgError` naming the field and index. Leading
batch axes shared by every field are allowed (results stacked by ``jax.vmap``), and
under tracing (``jit``/``vmap``/``grad``) or pytree utilities with non-array leaves no
check runs.

Non-finite values are **not** refused by the constructor: a model that fails on a
batch returns NaN, and the mapper's failure handling must be able to see that
result. Each dataclass offers ``is_finite()`` (a bool, no exception) and
``check_finite()`` (raises naming the first bad field and index); consumers in this
library call ``check_finite()`` (or mask with ``valid``) at their edges.

Modules
-------
:mod:`~lexisg_jax.protocols.roles` (the three protocols),
:mod:`~lexisg_jax.protocols.reconstruction` (:class:`RoomReconstruction`,
:class:`PairEstimate`), :mod:`~lexisg_jax.protocols.masks` (:class:`InstanceMasks`) and
:mod:`~lexisg_jax.protocols.checks` (the shared checks, :func:`check_images`,
:func:`check_frame_ids`).
"""

from .checks import IDENTITY_TOLERANCE, check_frame_ids, check_images  # noqa: F401  (IDENTITY_TOLERANCE: not in __all__)
from .masks import InstanceMasks
from .reconstruction import PairEstimate, RoomReconstruction
from .roles import CueEncoder, ObjectSegmenter, Reconstructor, TurnEstimator

__all__ = [
    "CueEncoder",
    "InstanceMasks",
    "ObjectSegmenter",
    "PairEstimate",
    "Reconstructor",
    "RoomReconstruction",
    "TurnEstimator",
    "check_frame_ids",
    "check_images",
]
