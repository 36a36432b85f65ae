# bevad train recipes/configs/denoise_s2.yaml policy.planner.num_inference_steps=2
# Denoising-steps ablation (paper, BevAD-M): same training, S=2 DDIM steps at validation/inference.
description: "Denoising steps: BevAD-M with S=2 DDIM steps at inference"
policy_preset: paper
policy:
  planner: {kind: diffusion, representation: disentangled, num_inference_steps: 2}
data: {batch_size: 16}
stage: joint
steps: 100000
