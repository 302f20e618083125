# Uniformly random actions: the floor that normalised scores start from.
algorithm: random
default: {}
tasks: {}
