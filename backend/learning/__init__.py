"""Learning from demonstration: pure computation over numpy arrays (no database, no web).

Read next to ``shared/papers/transparent-lfd-robot-therapy.txt`` §IV.
"""
