# bevad train recipes/configs/perception_pretrain.yaml output_dir=runs/bev_pretrain
# Stage 1 of the paper: detection-only BEV pre-training; ablation configs start from it (init_from).
description: "Stage 1: BEV perception warm-up with detection supervision only (reference pretrain.py, batch 8)"
policy_preset: paper
data: {batch_size: 8, snippet_length: 20}
stage: perception
steps: 50000
