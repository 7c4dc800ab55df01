# @package _global_
# Model selection for experiment 2 on validation data (seed 0, 40 training + 10 validation runs;
# the test set is not decoded): states x mixture components per model on the 8-sensor features;
# each job adds its validation row to the generated table in docs/recognition.md. The best
# settings are those of hmm2torch/conf/experiment/rover_{8,6,2}.yaml (one choice for all three feature sets).
#   python scripts/recognize.py -m experiment=select_rover
defaults:
  - rover_8
  - _self_
name: select_rover
cache_dir: outputs/recognize/cache
validation:
  only: true
docs:
  select_section: select_rover
hydra:
  sweeper:
    params:
      hmm.n_states: 5,8
      hmm.n_components: 1,2
