# @package _global_

# Stand-in of SAM 2.1 Hiera-L's config: the model node that build_sam2_video_predictor
# composes, overrides (_target_) and instantiates.
model:
  _target_: sam2.modeling.sam2_base.SAM2Base
  image_size: 1024
  shift: [2, 1]
