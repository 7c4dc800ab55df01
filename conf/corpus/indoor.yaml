# Indoor corridor (experiment 1): 50 training + 40 test passes, back and forth.
_target_: hmm2torch.sim.indoor.simulate_corpus
name: indoor
n_train: 50
n_test: 40
seed: 0
noise_scale: 1.0
# Sensor faults (hmm2torch.sim.faults, docs/corpora.md); off: the clean corpus, byte for byte.
faults:
  enabled: false
  seed: 0                        # redraws the faults, never the clean readings
  fraction: 0.5                  # of the runs of each split in `splits` (when `runs` is empty)
  runs: []                       # run ids, e.g. [train_003, test_010]
  splits: [train, test]
  kinds: [dropout, spike, stuck, drift, dead]
  sensors: []                    # the sensors faults may hit (empty: all)
  events_per_run: [1, 2]         # stuck / drift / dead faults per faulty run
  dropout_rate: 0.05             # expected fraction of a sensor's readings missing (NaN)
  dropout_burst_frames: [1, 1]   # burst length; [1, 1]: each reading missing independently
  spike_rate: 0.01               # expected fraction of readings spiked
  spike_frames: [1, 1]
  spike_amplitude: [0.3, 0.8]    # fraction of the sensor's range
  stuck_duration_s: [5.0, 20.0]
  drift_duration_s: [20.0, 60.0]
  drift_rate: [0.05, 0.2]        # fraction of the sensor's range per minute
  dead_reading: low              # low | high | hold | missing
