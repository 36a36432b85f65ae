# bevad train recipes/configs/tokenizer_p2_masked.yaml init_from=runs/bev_pretrain
# Tokenizer ablation (paper Table 2): patch size p=2 with the crop mask, frozen pre-trained BEV.
description: "Tokenizer ablation: p=2 (pool 1 x unshuffle 2) with the crop mask, frozen BEV"
policy_preset: paper
policy:
  tokenizer: {pool: 1, unshuffle: 2, mask_mode: crop, masking: always}
data: {batch_size: 8}
stage: planning
freeze_bev: true
steps: 50000
