# bevad train recipes/configs/scaling_point_1.yaml data.dataset=runs/world/data
# Data-scaling study (paper Fig. 1): cumulative split 1 of 5, each double the previous, same scenario mix.
description: "Data scaling: point planner on cumulative split 1 of 5 (x2 the smallest)"
policy_preset: paper
policy:
  planner: {kind: point, representation: disentangled, num_inference_steps: 2}
data: {split: scaling_1, batch_size: 16}
stage: joint
steps: 100000
