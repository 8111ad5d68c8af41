"""`datagen study`: the whole marker study in one command, with every finished step reused.

render train + test -> variants I-V -> noise grid on I -> train one model per dataset and seed ->
predict on the markerless test split (and I, II on the marker test split: the paper's Table 3) ->
evaluate -> STUDY/report.md with tables, plots and a reading of the paper's orderings.
"""
from __future__ import annotations

from .compare import compare_orderings
from .plan import SCALES
from .run import run_study

__all__ = ["SCALES", "compare_orderings", "run_study"]
