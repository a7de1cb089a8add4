"""Analysis of runs: metrics from bags and ``.npz`` records (:mod:`.analysis`) and the report
with the paper's figures (:mod:`.report`)."""
