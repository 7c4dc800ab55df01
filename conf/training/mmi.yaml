defaults:
  - gradient
objective: mmi
