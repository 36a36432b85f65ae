# bevad train recipes/configs/no_camera_aug.yaml init_from=runs/bev_pretrain
description: "Ablation: BevAD-M recipe without the BEV camera augmentation (reference bev-tok4-masked-noaug)"
policy_preset: paper
data: {augment: false, batch_size: 8}
stage: planning
freeze_bev: true
steps: 50000
