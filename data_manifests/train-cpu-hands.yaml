# `light-hoi train --dataset out/demo --preset cpu --config data_manifests/train-cpu-hands.yaml --out runs/cpu-hands`:
# the `cpu` preset with the paper's foot-skating term weighted 50 (as train-cpu-fs50.yaml) and each
# finger joint given to the network as its offset from its own wrist (`data.joints: hand_local`;
# the body's 22 joints stay positions). Measured 2026-12-22 on the demo's 22 test rows, LIGHT
# guidance, 50 DDIM steps (README, "A CPU-sized model", the fingers from their wrists): seed 0,
# 12 samples a row: R@3 0.697, FSR 1.96x the ground truth's, penetration 1.60x, jitter 1.36x,
# bones 4.67 mm, 28.8 minutes of training on 2 cores: the issue's five targets, raw. Seed 1
# (`seed: 1`, `data: {seed: 1}`), 12 samples a row: R@3 0.701, FSR 2.13x, penetration 2.26x (over
# the 2x asked), jitter 1.07x, bones 4.34 mm, 28.4 minutes. Seed 2 (2026-12-24): R@3 0.689, FSR
# 3.60x, penetration 2.00x, jitter 1.06x, bones 4.74 mm, 25.6 minutes; seed 0 again on another
# machine: 0.773, 2.40x, 1.89x, 1.39x, 4.38 mm; seed 1 again on a third machine: 0.697, 1.56x,
# 2.72x, 1.03x, 4.40 mm. Penetration over the five: 1.60x-2.72x. train-cpu-hands-pen.yaml adds
# the penetration term (seed 1: 1.88x; less contact); train-cpu-hands-first.yaml takes every
# window from its sequence's first frame (the samples begin the action where the data does).
data: {joints: hand_local}
loss: {fs: 50.0}
