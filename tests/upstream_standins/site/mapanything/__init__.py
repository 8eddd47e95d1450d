"""Stand-in for the ``mapanything`` package (facebookresearch/map-anything).

Only what the adapter reaches is here, with upstream's names, signatures, output
shapes and global Hydra behaviour; the network is replaced by the known scene of
:mod:`upstream_standins.scene`.
"""
