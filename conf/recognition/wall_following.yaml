# Real SCITOS G5 wall-following log: one track, the controller's navigation command per frame;
# every command is a model (no background), any sequence of commands.
tracks: [command]
background: []
grammar:
  command: "(Move-Forward | Sharp-Right-Turn | Slight-Right-Turn | Slight-Left-Turn)+"
estimate_edges: true       # edge probabilities from the training part's command sequence
edge_smoothing: 0.5
entry_penalty: 0.0
grammar_scale: 1.0
penalty_sweep: [10.0, 5.0, 0.0, -5.0, -10.0]
scored_labels: [Move-Forward, Sharp-Right-Turn, Slight-Right-Turn, Slight-Left-Turn]
tolerance: 5               # frames (~0.55 s at 9 Hz)
min_insertion_width: 0.0   # every insertion counts
width_column: null         # no travelled distance in the log: widths in frames
paper: null                # the paper has no such experiment
