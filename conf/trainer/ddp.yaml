# Multi-process data parallel EM (statistics all-reduced each epoch); gloo on CPU.
defaults:
  - cpu
strategy: ddp
devices: 2
