# bevad train recipes/configs/denoise_s10.yaml policy.planner.num_inference_steps=10
# Denoising-steps ablation (paper, BevAD-M): same training, S=10 DDIM steps at validation/inference.
description: "Denoising steps: BevAD-M with S=10 DDIM steps at inference"
policy_preset: paper
policy:
  planner: {kind: diffusion, representation: disentangled, num_inference_steps: 10}
data: {batch_size: 16}
stage: joint
steps: 100000
