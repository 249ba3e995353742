# `light-hoi train --dataset out/demo --preset cpu --config data_manifests/train-cpu-hands-pen.yaml --out runs/cpu-hands-pen`:
# train-cpu-hands.yaml (the `cpu` preset, `loss.fs: 50`, fingers from their wrists) with the
# penetration term: the object's surface points may lie no deeper inside the body's capsules than
# they do in the data (`loss.pen`, the object placed by its true pose). Measured 2026-12-24, seed 1
# (`seed: 1`, `data: {seed: 1}`) beside the same recipe without the term on the same machine, the
# demo's 22 test rows, LIGHT guidance, 50 DDIM steps, 12 samples a row (README, "A CPU-sized
# model", keeping the body out of the object): penetration 1.88x the ground truth's against 2.72x,
# R@3 0.735 against 0.697, FSR 2.57x against 1.56x, jitter 0.89x against 1.03x, bones 4.22 mm
# against 4.40, 20.2 minutes of training against 18.4; but the hands touch the object less
# (C_F1 0.278 against 0.348, contact ratio 0.172 against 0.212, the data's 0.319) and the body
# moves slower (0.61x the data's speed against 0.72x). Seed 2 (`seed: 2`, `data: {seed: 2}`):
# penetration 1.75x, R@3 0.769, jitter 0.99x, C_F1 0.310, but FSR 5.96x and bones 5.06 mm, over
# the 5x and 5 mm asked. Use it where penetration matters more than contact; train-cpu-hands.yaml
# stays the recipe to use. A fifth of the weight (`loss: {fs: 50.0, pen: 100.0}`) keeps the contact
# (C_F1 0.359 / 0.341, seeds 1 / 2): penetration 1.72x / 2.18x, bones 4.38 / 5.24 mm.
data: {joints: hand_local}
loss: {fs: 50.0, pen: 500.0}
