# 3DGS-MCMC (Kheradmand et al., NeurIPS 2024) as gsplat's MCMCStrategy; docs/methods.md.
# When it relocates and grows: schedule.densify_from / densify_until / densify_every
# (gsplat's refine_start_iter / refine_stop_iter / refine_every).
name: mcmc
cap_max: 1000000        # the most Gaussians
growth: 0.05            # n -> int((1 + growth) n) per refinement, up to cap_max
min_opacity: 0.005      # relocated at or below this opacity
n_max: 51               # copies per source resolved by the relocation formula
noise_lr: 5.0e5         # position noise x the current means lr; 0: none
noise_opacity_k: 100.0  # noise gate sigmoid(-k (opacity - t))
noise_opacity_t: 0.005
opacity_reg: 0.01       # loss term: lambda mean(sigmoid(opacity logits))
scale_reg: 0.01         # loss term: lambda mean(exp(log-scales))
