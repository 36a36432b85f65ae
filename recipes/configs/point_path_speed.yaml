# bevad train recipes/configs/point_path_speed.yaml init_from=runs/bev_pretrain
# Planner x representation (paper Table 3): point planner, path + speed output.
description: "Planner ablation: point planner with the disentangled (path + speed) representation"
policy_preset: paper
policy:
  planner: {kind: point, representation: disentangled, num_inference_steps: 10}
data: {batch_size: 8}
stage: planning
freeze_bev: true
steps: 50000
