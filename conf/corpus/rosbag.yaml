# Your own ROS 1 / ROS 2 bags (sqlite3 or MCAP; hmm2torch.corpora.loaders.rosbag_corpus; needs
# the `rosbags` package, extra `corpora`): one bag = one run, topics sampled and held on a frame clock.
#   python scripts/recognize.py corpus=rosbag features=table recognition=table \
#     corpus.path=bags/run1 'corpus.topics={/sonar_front:{front:range},/imu:{roll:orientation.x}}' \
#     corpus.frame_period=0.1 corpus.label_topic=/label 'corpus.labels=[corridor,door]' \
#     'recognition.grammar="(corridor | door)+"'
# Copy this file to conf/corpus/<mine>.yaml to keep your settings.
_target_: hmm2torch.corpora.loaders.rosbag_corpus
_convert_: all
name: null
path: ???                  # a bag (file or ROS 2 bag folder), a glob or a list; relative: from where the command started
files: null                # or {train: [...], test: [...], validation: [...]}: split by bag
topics: ???                # {topic: {column: field path}}, e.g. {/range: {front: range}, /imu: {ax: linear_acceleration.x}}
units: null                # {column: unit}
frame_period: 0.1          # s between frames of the clock (from the first message)
time: header               # header: a message's header.stamp when it has one, else the receive time;
                           # receive: always the time the bag recorded it
# --- labels: a string topic or a segment file (not both)
track: label
label_topic: null          # e.g. /label (std_msgs/String), held like the sensor topics
label_field: data
segments: null             # or a CSV start,end,label (+ file) in s from the bag's first message
segment_units: time
fill_label: null
labels: ???                # the allowed labels, in model order
# --- split in time (with path): train | validation | test, cuts at label boundaries
train_fraction: 0.6
validation_fraction: 0.0
snap: true
