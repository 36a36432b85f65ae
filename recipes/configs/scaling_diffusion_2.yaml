# bevad train recipes/configs/scaling_diffusion_2.yaml data.dataset=runs/world/data
# Data-scaling study (paper Fig. 1): cumulative split 2 of 5, each double the previous, same scenario mix.
description: "Data scaling: diffusion planner on cumulative split 2 of 5 (x4 the smallest)"
policy_preset: paper
policy:
  planner: {kind: diffusion, representation: disentangled, num_inference_steps: 2}
data: {split: scaling_2, batch_size: 16}
stage: joint
steps: 100000
