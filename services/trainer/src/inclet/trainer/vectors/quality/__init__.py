"""Offline quality of task vectors: do an encoder's vectors separate the tasks before any policy is trained?

An env's train, test and novel instructions are encoded (`encoding`) and scored by task (`scores`: 1-NN,
nearest centroid, silhouette), raw and standardised as the trainer feeds them; only the train-set scores
(leave-one-out, held-out phrasings) choose a configuration, never the test or novel sets. `report` writes the
tables, PCA figures and sample demos; `inclet-trainer evaluate-vectors` runs it all (`evaluate`).
"""
