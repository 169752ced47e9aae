# per-step loss weights (loss.LossWeights); tracking [p, v, e_R, Omega] x3 each,
# estimation [p, v, d_f, R, Omega, d_tau] x3 each, effort lambda_u
_target_: metatune_torch.loss.LossWeights
w_x: [1.0, 1.0, 1.0, 0.05, 0.05, 0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
w_xh: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.01, 0.01, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0]
lambda_u: 1.0e-4
