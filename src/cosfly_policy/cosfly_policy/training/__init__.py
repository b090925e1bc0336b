"""The training recipe: data from expert rollouts, windows and buckets, the training stages."""
