# bevad train recipes/configs/bevad_s.yaml data.dataset=runs/world/data
# CPU variant: bevad train recipes/configs/bevad_s.yaml tiny=true
description: "BevAD-S: as BevAD-M but trained on the base route set only (data-scaling split 1 of 5)"
policy_preset: paper
policy:
  planner: {kind: diffusion, representation: disentangled, num_inference_steps: 2}
data: {split: scaling_1, batch_size: 16, snippet_length: 20, augment: true}
stage: joint
steps: 100000
