# bevad train recipes/configs/tokenizer_p5_masked.yaml init_from=runs/bev_pretrain
# Tokenizer ablation (paper Table 2): patch size p=5 with the crop mask, frozen pre-trained BEV.
description: "Tokenizer ablation: p=5 (pool 1 x unshuffle 5) with the crop mask, frozen BEV"
policy_preset: paper
policy:
  tokenizer: {pool: 1, unshuffle: 5, mask_mode: crop, masking: always}
data: {batch_size: 8}
stage: planning
freeze_bev: true
steps: 50000
# The tiny preset's 32 x 32 BEV is not divisible by 5: its CPU variant uses 40 x 40.
tiny_overrides:
  - policy.scene.bev_height=40
  - policy.scene.bev_width=40
  - policy.perception.bev.bev_height=40
  - policy.perception.bev.bev_width=40
  - policy.tokenizer.bev_height=40
  - policy.tokenizer.bev_width=40
