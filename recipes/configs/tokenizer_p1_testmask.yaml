# bevad train recipes/configs/tokenizer_p1_testmask.yaml init_from=runs/bev_pretrain
description: "Tokenizer ablation: p=1 trained without the mask, crop mask applied at test time only"
policy_preset: paper
policy:
  tokenizer: {pool: 1, unshuffle: 1, mask_mode: crop, masking: test_only}
data: {batch_size: 8}
stage: planning
freeze_bev: true
steps: 50000
