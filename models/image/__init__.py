"""Image-only front-end: classical multi-view geometry, nothing downloaded.

:mod:`.sfm`            COLMAP (pycolmap) SIFT, matching, incremental mapping, bundle adjustment
:mod:`.motion`         still-camera / pure-rotation detection and rotation-only poses
:mod:`.densify`        plane-sweep stereo in JAX (vmapped over frames and planes)
:mod:`.pairs`          two-view Sim(3) of frame pairs (transition edges), scale from room depth
:mod:`.reconstructor`  the ``Reconstructor`` protocol: room batch -> ``RoomReconstruction``
:mod:`.cues`           pixel appearance descriptors, novelty score, room descriptors

Needs the ``image`` extra (``pip install "lexisg_jax[image]"``, which adds pycolmap).
"""
