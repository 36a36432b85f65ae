# bevad train recipes/configs/diffusion_path_speed.yaml init_from=runs/bev_pretrain
# Planner x representation (paper Table 3): diffusion planner, path + speed output.
description: "Planner ablation: diffusion planner with the disentangled (path + speed) representation"
policy_preset: paper
policy:
  planner: {kind: diffusion, representation: disentangled, num_inference_steps: 10}
data: {batch_size: 8}
stage: planning
freeze_bev: true
steps: 50000
