# bevad train recipes/configs/tokenizer_p1_full.yaml init_from=runs/bev_pretrain
description: "Tokenizer ablation: p=1, no mask (all 10,000 BEV cells are tokens), frozen BEV"
policy_preset: paper
policy:
  tokenizer: {pool: 1, unshuffle: 1, mask_mode: none, masking: never}
data: {batch_size: 8}
stage: planning
freeze_bev: true
steps: 50000
