"""Evaluation wing: the paper's metrics on a labelled set (:mod:`.metrics`), their report
(:mod:`.report`) and side-by-side figures (:mod:`.figure`). Not needed on the rover."""
