# Indoor places recognised independently on each side from that side's sonars only (the paper's
# "recognition is independently processed on each side"): each side's network sees the five
# sonars facing its wall (45-135 deg from the heading, front to back) after the causal 3-frame
# running minimum, so a door, a T or a hall on the other side cannot look like a place on this
# side. Models: corridor (background), start, end, T, door of this side; door_door is the
# scoring rule's pair of a left and a right door event facing each other (places.channel_events).
defaults:
  - indoor
  - _self_
background: [corridor]
grammar:
  left: "corridor* ((start_left | end_left | open_door_left | t_left) corridor+)* (start_left | end_left | open_door_left | t_left)?"
  right: "corridor* ((start_right | end_right | open_door_right | t_right) corridor+)* (start_right | end_right | open_door_right | t_right)?"
pair_places:
  relabel: false           # keep the per-side labels; min_overlap is the scoring rule's "facing"
opposite_places: null
track_features:
  left:
    _target_: hmm2torch.features.FeaturePipeline
    steps:
      - {_target_: hmm2torch.features.SideSelect, side: left, neighbours: 2}
      - {_target_: hmm2torch.features.RollingMin, window: 3}
      - {_target_: hmm2torch.features.Normalize}
  right:
    _target_: hmm2torch.features.FeaturePipeline
    steps:
      - {_target_: hmm2torch.features.SideSelect, side: right, neighbours: 2}
      - {_target_: hmm2torch.features.RollingMin, window: 3}
      - {_target_: hmm2torch.features.Normalize}
