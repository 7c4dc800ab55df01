# @package _global_
# Model selection for experiment 1 on validation data: every job trains on the 40 training runs of
# seed 0, chooses its decode-time point on the 10 validation runs and reports the best validation
# accuracy (recognised - inserted) as a row of the generated table in docs/recognition.md; the
# test set is not decoded. The best job's settings are those of conf/experiment/indoor.yaml.
#   python scripts/recognize.py -m experiment=select_indoor                      # states x mixtures (min-filtered sonars)
#   python scripts/recognize.py -m experiment=select_indoor features=indoor_all  # the raw sonars, one job
defaults:
  - indoor
  - _self_
name: select_indoor
cache_dir: outputs/recognize/cache
validation:
  only: true
docs:
  select_section: select_indoor
hydra:
  sweeper:
    params:
      recognition: indoor,indoor_per_side
      hmm.n_states: 5,7
      hmm.n_components: 1,2
