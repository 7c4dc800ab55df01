# Rover situations on the global track; level ground is the background ("silence") model.
tracks: [global]
background: [level_ground]
grammar:
  global: "level_ground? ((small_rock_left | small_rock_right | big_rock_left | small_hill | big_hill) level_ground)* (small_rock_left | small_rock_right | big_rock_left | small_hill | big_hill)?"
estimate_edges: true
edge_smoothing: 0.5
entry_penalty: 0.0
grammar_scale: 1.0
penalty_sweep: []
operating_point:
  # fixed before the select_rover* validation multiruns: 0 and +-{2, 5, 10, 20, 40} (> 0: an entry bonus, fewer deletions), -80
  entry_penalty: [40.0, 20.0, 10.0, 5.0, 2.0, 0.0, -2.0, -5.0, -10.0, -20.0, -40.0, -80.0]
  grammar_scale: [1.0, 3.0]
  criterion: recognized    # the most recognitions among the points inserting at most max_inserted %
  max_inserted: 22.0       # the insertion budget of the 8-sensor target (rover_6: 30, rover_2: 15)
scored_labels: [big_rock_left, small_rock_left, small_rock_right, big_hill, small_hill]
tolerance: 10              # frames
min_insertion_width: 0.0   # the paper gives no rover threshold: every insertion counts
width_column: distance
paper: rover_8
