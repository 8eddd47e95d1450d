overall_prob: 1
dropout_prob: 0
