# The values and first derivatives of the six wheel currents: the paper used the derivatives only;
# the values beside them (Derivative keep: true) were chosen on validation data by the rover selection
# multiruns (experiment=select_rover, select_rover_6, select_rover_2: features.steps.1.keep=false,true).
_target_: hmm2torch.features.FeaturePipeline
resample_step: null
steps:
  - _target_: hmm2torch.features.SelectSensors
    columns: [current_lf, current_lm, current_lr, current_rf, current_rm, current_rr]
  - _target_: hmm2torch.features.Derivative
    keep: true             # [x, dx/dt]; false: dx/dt only (the paper's features)
    window: 2              # frames in the least-squares slope (2: the first difference x[t] - x[t-1])
  - _target_: hmm2torch.features.Normalize
