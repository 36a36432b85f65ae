# bevad train recipes/configs/bevad_m.yaml data.dataset=runs/world/data
# CPU variant: bevad train recipes/configs/bevad_m.yaml tiny=true
description: "BevAD-M: diffusion planner, path + speed, tokenizer p=4 with crop mask, S=2, all routes, trained end to end"
policy_preset: paper
policy:
  planner: {kind: diffusion, representation: disentangled, num_inference_steps: 2}
data: {split: train, batch_size: 16, snippet_length: 20, augment: true}
stage: joint
freeze_bev: false
steps: 100000
