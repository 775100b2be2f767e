"""Scenes with known truth: the synthetic scenes rendered here (``synth``) and readers of the real photo
sets in ../shared/data (``datasets``). Used by the sample run, the tests and the bench; no stage imports it."""
