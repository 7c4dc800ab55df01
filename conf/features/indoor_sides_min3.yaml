# The side-looking sonars only: the five facing each wall (45-135 deg left, 225-315 deg right),
# without the front and back sonars (which see the corridor around the robot, i.e. where it is,
# not what is beside it), after the causal 3-frame running minimum, normalised.
_target_: hmm2torch.features.FeaturePipeline
steps:
  - _target_: hmm2torch.features.SelectSensors
    columns: [sonar_02, sonar_03, sonar_04, sonar_05, sonar_06, sonar_10, sonar_11, sonar_12, sonar_13, sonar_14]
  - _target_: hmm2torch.features.RollingMin
    window: 3
  - _target_: hmm2torch.features.Normalize
