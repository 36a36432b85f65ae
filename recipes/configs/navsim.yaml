# bevad train recipes/configs/navsim.yaml data.dataset=runs/navsim/data
# NAVSIM variant: 8 poses with heading over 4 s (0.5 s apart), scored with PDMS.
description: "NAVSIM variant: diffusion planner on the NAVSIM trajectory (8 poses, x/y/heading, 4 s)"
policy_preset: paper
policy:
  planner: {kind: diffusion, representation: navsim, num_inference_steps: 2}
data: {batch_size: 16}
stage: joint
steps: 100000
