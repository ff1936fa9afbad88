"""Offline quality of task vectors: do an encoder's vectors separate the tasks before any policy is trained?

For each env and method, the train, test and novel instructions (`inclet.envs.instructions.novel_phrasings`)
are encoded through a running encoder (`encoding`). Scores (`scores`), each on the raw vectors and on vectors
standardised per dimension with train statistics (as the trainer feeds them): leave-one-out 1-NN within the train
set (the score to choose a configuration on), 1-NN task accuracy (cosine) of test and novel instructions against
the train ones, nearest-centroid accuracy (cosine to each task's mean train vector) and the cosine silhouette of
all vectors by task. A PCA figure per env (colour = task, marker = split), the demo parse rate and a sample of
demos per task complete the picture (`report`). `inclet-trainer evaluate-vectors` writes it all (`evaluate`).
"""
