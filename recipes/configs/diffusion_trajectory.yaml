# bevad train recipes/configs/diffusion_trajectory.yaml init_from=runs/bev_pretrain
# Planner x representation (paper Table 3): diffusion planner, trajectory output.
description: "Planner ablation: diffusion planner with the entangled (trajectory) representation"
policy_preset: paper
policy:
  planner: {kind: diffusion, representation: entangled, num_inference_steps: 10}
data: {batch_size: 8}
stage: planning
freeze_bev: true
steps: 50000
