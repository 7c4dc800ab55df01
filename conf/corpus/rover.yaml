# Outdoor rover (experiment 2): 50 training + 40 test straight runs.
_target_: hmm2torch.sim.rover.simulate_corpus
name: rover
n_train: 50
n_test: 40
seed: 0
noise_scale: 1.0
# Sensor and wheel faults (hmm2torch.sim.faults, docs/corpora.md); off: the clean corpus, byte for byte.
faults:
  enabled: false
  seed: 0                        # redraws the faults, never the clean readings
  fraction: 0.5                  # of the runs of each split in `splits` (when `runs` is empty)
  runs: []                       # run ids, e.g. [train_003, test_010]
  splits: [train, test]
  kinds: [dropout, spike, stuck, drift, dead, wheel_stuck, wheel_broken]
  sensors: []                    # the sensors faults may hit (empty: all)
  wheels: []                     # the wheels wheel faults may hit (empty: every driven wheel)
  events_per_run: [1, 2]         # stuck / drift / dead / wheel faults per faulty run
  dropout_rate: 0.05             # expected fraction of a sensor's readings missing (NaN)
  dropout_burst_frames: [1, 1]   # burst length; [1, 1]: each reading missing independently
  spike_rate: 0.01               # expected fraction of readings spiked
  spike_frames: [1, 1]
  spike_amplitude: [0.3, 0.8]    # fraction of the sensor's range
  stuck_duration_s: [5.0, 20.0]
  drift_duration_s: [20.0, 60.0]
  drift_rate: [0.05, 0.2]        # fraction of the sensor's range per minute
  dead_reading: low              # low | high | hold | missing
  wheel_stuck_duration_s: [10.0, 40.0]
  wheel_stuck_turn_deg_per_m: [4.0, 12.0]   # turn towards the stuck wheel's side
  wheel_stuck_speed: [0.6, 0.85]            # speed factor while stuck
  wheel_stuck_current: [4.0, 6.0]           # A, the stalled motor
  wheel_stuck_drag: 1.0                     # extra load on the other wheels, in wheel shares
  wheel_broken_turn_deg_per_m: [1.0, 4.0]
  wheel_broken_speed: [0.85, 1.0]
