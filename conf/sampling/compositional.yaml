# The 76 expert tasks of the split are read from this dataset, the other train tasks from
# the chosen dataset.
name: compositional
expert_dataset: expert
