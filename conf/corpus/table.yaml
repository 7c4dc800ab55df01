# Your own CSV / Parquet logs (hmm2torch.corpora.loaders.table_corpus): one file = one run.
#   python scripts/recognize.py corpus=table features=table recognition=table \
#     corpus.path=logs/run1.csv corpus.label_column=label 'corpus.labels=[walk,turn]' \
#     'recognition.grammar="(walk | turn)+"'
# Copy this file to conf/corpus/<mine>.yaml to keep your settings. Unknown columns, labels outside
# `labels`, bad fractions and empty splits are refused naming the key and the file.
_target_: hmm2torch.corpora.loaders.table_corpus
_convert_: all
name: null                 # corpus name (default: the file's stem)
# --- files: give path (each file cut in time) or files (split by file), not both
path: ???                  # a file, a glob (logs/*.csv) or a list; relative: from where the command started
files: null                # or {train: [a.csv, b.csv], test: [c.csv], validation: [d.csv]} (globs allowed)
# --- columns
sensors: null              # [col, ...] or {sensor_name: column}; null: every column but time / labels
sensor_prefix: null        # or every column whose name starts with this (e.g. S for S1..S24)
time_column: null          # time stamps in s; null: frames frame_period s apart
frame_period: null         # s between frames without a time column (null: 1 / rate_hz, else 1 s)
rate_hz: null              # or the frame rate in Hz
unit: ""                   # one unit for every sensor, or {sensor: unit}
low: null                  # valid range: one value or {sensor: value} (null: unbounded)
high: null
no_echo: null              # the reading of a range sensor without an echo (its maximum range)
ring_first_deg: 0.0        # with ring_step_deg: sensors in column order form a ring,
ring_step_deg: null        #   angle_i = ring_first_deg + i * ring_step_deg (counter-clockwise > 0)
# --- labels: a label column or a segment file (not both)
track: label               # the label track's name (recognition=table decodes this track)
label_column: null         # the column of per-row labels
segments: null             # or a CSV with columns start,end,label (+ file with several data files)
segment_units: time        # time: start <= t < end on the time axis; frame: row indices, half-open
fill_label: null           # label of frames in no segment (null: an error)
labels: ???                # the allowed labels, in model order (recognition=table scores them)
# --- split in time (with path): train | validation | test, cuts at label boundaries
train_fraction: 0.6
validation_fraction: 0.0   # > 0: a validation part after the training part (operating point)
snap: true                 # move each cut to the nearest label boundary
