"""Offline quality of task vectors: do an encoder's vectors separate the tasks before any policy is trained?

For each env and method, the train, test and novel instructions (`inclet.envs.instructions.novel_phrasings`)
are encoded through a running encoder (`encoding`). Scores (`scores`), each on the raw vectors and on vectors
standardised per dimension with train statistics (as the trainer feeds them):
- two 1-NN scores within the train set, to choose a configuration on: leave-one-out, and held-out phrasings
  (each third of every task's phrasings against the rest; on CLEVR-Robot that leaves templates out, as the
  test split does);
- 1-NN task accuracy (cosine) of test and novel instructions against the train ones;
- nearest-centroid accuracy (cosine to each task's mean train vector) and the cosine silhouette of all vectors
  by task.
A PCA figure per env (colour = task, marker = split), the demo parse rate and a sample of demos per task
complete the picture (`report`). `inclet-trainer evaluate-vectors` writes it all (`evaluate`).
"""
