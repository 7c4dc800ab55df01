# Template recognition for your own data (corpus=table / corpus=rosbag): one track (the corpus's
# `track`), one HMM2 per label, no background, scored on every label of `corpus.labels`.
# The grammar must be given, e.g. any sequence of the labels:
#   'recognition.grammar="(walk | turn | stop)+"'
# Copy to conf/recognition/<mine>.yaml to keep it (a dict {track: grammar} also works).
tracks: ["${corpus.track}"]
background: []             # labels not scored as events (e.g. a plain corridor)
grammar: ???               # over the label names; whitespace separates tokens
estimate_edges: true       # edge probabilities from the training runs' label sequences
edge_smoothing: 0.5
entry_penalty: 0.0
grammar_scale: 1.0
penalty_sweep: []          # e.g. [10.0, 0.0, -10.0]: decode the test runs again at each entry penalty
operating_point: null      # with validation runs (corpus.validation_fraction > 0 or files.validation), e.g.
                           # {entry_penalty: [0.0, -10.0, -20.0], grammar_scale: [1.0], criterion: accuracy}
scored_labels: ${corpus.labels}
tolerance: 5               # frames an event boundary may be off
min_insertion_width: 0.0
width_column: null
paper: null
