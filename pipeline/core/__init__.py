"""The shared core of LATMOS, used by the main job, the automata benchmark and the planner: the task
model (:mod:`.model`: encoder slot → causal backbone → heads), its encoders (:mod:`.encoders`) and
backbones (:mod:`.backbones`), negative synthesis on prefix hashes (:mod:`.negatives`), the error
contract (:mod:`.errors`), atomic file I/O (:mod:`.io`), progress bars (:mod:`.progress`) and the
learning-rate schedule (:mod:`.optim`). It imports nothing above it.
"""
