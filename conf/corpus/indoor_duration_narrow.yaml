# Duration study, variant "narrow": the T-intersection is 1.4 m wide (default 2 m) with a side
# corridor only 3.6 m deep (a room is 3.5 m deep behind its wall), so its sonar profile is close to
# an open door's and the two differ mainly in length (T ~22 frames, doors ~17); every door and
# the T keep one width (small duration spread). Everything else as conf/corpus/indoor.yaml.
_target_: hmm2torch.sim.indoor.simulate_corpus
name: indoor_duration_narrow
n_train: 50
n_test: 40
seed: 0
noise_scale: 1.0
t_north: [14.0, 15.4]
t_depth: 3.6
