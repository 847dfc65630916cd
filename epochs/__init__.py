"""The epoch stream: a log turned into gate-ready epochs (corrections, single-point fix, candidates,
labels, noise), one builder for running, training, evaluation and labelling."""
