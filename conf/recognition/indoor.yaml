# Indoor places, recognised independently on each side (the paper's "recognition is independently
# processed on each side"); the corridor is the background ("silence") model.
tracks: [left, right]
background: [corridor]
grammar:
  left: "corridor? ((start_left | end_left | open_door_left | t_left) corridor)* (start_left | end_left | open_door_left | t_left)?"
  right: "corridor? ((start_right | end_right | open_door_right | t_right) corridor)* (start_right | end_right | open_door_right | t_right)?"
estimate_edges: true       # edge probabilities from the training runs' label sequences
edge_smoothing: 0.5
entry_penalty: 0.0         # log-weight per entry into a model (word insertion penalty); or {model: value, default: v}
grammar_scale: 1.0
penalty_sweep: [0.0, -5.0, -10.0, -20.0, -40.0]
# scoring: the paper's 9 places; a left and a right open door that overlap are one door_door
indoor_channels: true
scored_labels: [start_right, end_right, t_right, open_door_right, start_left, end_left, t_left, open_door_left, door_door]
tolerance: 5               # frames (10 cm each): a place must overlap its true position +- 50 cm
min_insertion_width: 0.8   # m: the paper counts an insertion only if wider than 80 cm
width_column: distance     # true travelled distance
paper: indoor
