# bevad train recipes/configs/scaling_diffusion_4.yaml data.dataset=runs/world/data
# Data-scaling study (paper Fig. 1): cumulative split 4 of 5, each double the previous, same scenario mix.
description: "Data scaling: diffusion planner on cumulative split 4 of 5 (x16 the smallest)"
policy_preset: paper
policy:
  planner: {kind: diffusion, representation: disentangled, num_inference_steps: 2}
data: {split: scaling_4, batch_size: 16}
stage: joint
steps: 100000
