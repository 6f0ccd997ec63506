# Hyperparameters of the demo model (edge-models train --hyp): upstream-style defaults, except
# nbs (nominal batch) = the batch size used, 16: no gradient accumulation, weight decay unscaled.
nbs: 16
