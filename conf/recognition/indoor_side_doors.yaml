# Indoor places with side-aware door models: each side's network recognises the doors of its own
# side only (open_door_* trained on every door of that side, facing a door or a plain wall), with
# "plain wall here, a door or a T on the other side" as background (opposite_door, opposite_t);
# no door_door model. The paired place is formed by the scoring rule alone
# (places.channel_events: a left and a right door event facing each other are one door_door).
defaults:
  - indoor
  - _self_
grammar:
  left: "(corridor | opposite_door | opposite_t)* ((start_left | end_left | open_door_left | t_left) (corridor | opposite_door | opposite_t)+)* (start_left | end_left | open_door_left | t_left)?"
  right: "(corridor | opposite_door | opposite_t)* ((start_right | end_right | open_door_right | t_right) (corridor | opposite_door | opposite_t)+)* (start_right | end_right | open_door_right | t_right)?"
pair_places:
  relabel: false           # keep the per-side labels; min_overlap is the scoring rule's "facing"
opposite_places:
  labels:                  # own side plain wall where the other side shows a door or a T
    left: {open_door_right: opposite_door, t_right: opposite_t}
    right: {open_door_left: opposite_door, t_left: opposite_t}
