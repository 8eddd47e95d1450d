defaults:
  - default

overall_prob: 0
dropout_prob: 1
