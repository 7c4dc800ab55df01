# Duration study, variant "spread": as indoor_duration_narrow, but every pass re-draws each door's
# width in 0.9 +- 0.2 m and the T's width in 1.4 +- 0.3 m, so both lengths spread and overlap
# at their edges (doors ~15-20 frames, T ~19-26).
_target_: hmm2torch.sim.indoor.simulate_corpus
name: indoor_duration_spread
n_train: 50
n_test: 40
seed: 0
noise_scale: 1.0
t_north: [14.0, 15.4]
t_depth: 3.6
door_width_spread: 0.2
t_width_spread: 0.3
