# Indoor places, recognised independently on each side (the paper's "recognition is independently
# processed on each side"); the corridor is the background ("silence") model.
tracks: [left, right]
background: [corridor, opposite_door, opposite_t]
grammar:
  left: "(corridor | opposite_door | opposite_t)* ((start_left | end_left | open_door_left | door_door | t_left) (corridor | opposite_door | opposite_t)+)* (start_left | end_left | open_door_left | door_door | t_left)?"
  right: "(corridor | opposite_door | opposite_t)* ((start_right | end_right | open_door_right | door_door | t_right) (corridor | opposite_door | opposite_t)+)* (start_right | end_right | open_door_right | door_door | t_right)?"
# a left and a right open door facing each other are one door_door place with a model of its own on
# each side (the single-door models then only see a plain opposite wall; places.pair_places)
pair_places:
  tracks: [left, right]
  labels: [open_door_left, open_door_right]
  paired: door_door
  min_overlap: 0.5         # "across from each other": overlapping by >= half the shorter door (0: any overlap)
# plain wall on this side while the other side shows a door or a T: background models of their own
# (each side's corridor model is then trained on plain corridor only; places.opposite_places)
opposite_places:
  tracks: [left, right]
  background: corridor
  labels:
    left: {open_door_right: opposite_door, door_door: opposite_door, t_right: opposite_t}
    right: {open_door_left: opposite_door, door_door: opposite_door, t_left: opposite_t}
  min_length: 5
estimate_edges: true       # edge probabilities from the training runs' label sequences
edge_smoothing: 0.5
entry_penalty: 0.0         # log-weight per entry into a model (word insertion penalty); or {model: value, default: v}
grammar_scale: 1.0
penalty_sweep: []          # extra test-set decodes at these penalties (diagnostics only; the point is chosen on validation)
operating_point:           # decode-time settings chosen on the validation runs (no retraining)
  entry_penalty: [20.0, 10.0, 0.0, -20.0, -40.0, -60.0, -80.0, -100.0, -130.0]   # > 0: an entry bonus
  grammar_scale: [1.0, 3.0]
  criterion: recognized    # the most recognitions among the points inserting at most max_inserted % (or accuracy: recognised - inserted)
  max_inserted: 14.0       # the insertion budget (a third of the paper's 42 %)
# scoring: the paper's 9 places; a left and a right open door that overlap are one door_door
scored_labels: [start_right, end_right, t_right, open_door_right, start_left, end_left, t_left, open_door_left, door_door]
tolerance: 5               # frames (10 cm each): a place must overlap its true position +- 50 cm
min_insertion_width: 0.8   # m: the paper counts an insertion only if wider than 80 cm
width_column: distance     # true travelled distance
paper: indoor
