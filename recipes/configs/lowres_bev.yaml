# bevad train recipes/configs/lowres_bev.yaml
# The paper's "low-res BEV" alternative: a native 25 x 25 BEV (3.2 m cells) and no patchifying.
description: "Low-res BEV: native 25x25 BEV over +-40 m, no tokenizer pooling, crop 12/12/8 cells"
policy_preset: paper
policy:
  scene: {bev_height: 25, bev_width: 25}
  perception: {bev: {bev_height: 25, bev_width: 25}}
  tokenizer: {bev_height: 25, bev_width: 25, pool: 1, unshuffle: 1, mask_mode: crop, ahead: 12, behind: 12, side: 8}
data: {batch_size: 8}
stage: joint
steps: 50000
