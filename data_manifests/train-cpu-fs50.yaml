# `light-hoi train --dataset out/demo --preset cpu --config data_manifests/train-cpu-fs50.yaml --out runs/cpu-fs50`:
# the `cpu` preset with the paper's foot-skating term weighted 50 (the preset's 20). Measured
# 2026-12-21 on the demo's 22 test rows, LIGHT guidance, 50 DDIM steps, 4 samples a row (README,
# "A CPU-sized model"): R@3 0.716, FSR 3.1x the ground truth's, penetration 0.75x, jitter 1.30x,
# bones 5.5 mm (the issue's <= 5 mm missed; `sample --skeleton-fit` holds them beside the raw
# samples), 26.6 minutes of training on 2 cores. With 8 more samples a row (12 in all): R@3 0.746,
# FSR 2.3x, penetration 0.93x, jitter 1.29x, bones 5.6 mm. Training seed 1 (`seed: 1`, `data:
# {seed: 1}`), 12 samples a row: R@3 0.758, FSR 4.2x, penetration 1.71x, jitter 1.08x, bones 7.1 mm;
# seed 2, 4 samples a row: R@3 0.682, FSR 5.4x, penetration 2.87x, jitter 1.00x, bones 6.1 mm.
# The preset itself is unchanged: the ablation recipes train with it.
loss: {fs: 50.0}
