"""The paper's uBot experiment (section 5, appendix B) end to end, behind ``cst-torchrl ubot``.

12 demonstrations (3 degraded) -> one batched segmentation over the six abstractions -> flagging
-> merging into one chain -> a regressed policy per skill -> replay from perturbed starts, with
"demonstrations needed" per skill (Figure 6). Modules, one job each:

* ``data``: demonstrations, the segmentation target (idle steps), batched segmentation;
* ``metrics``: a chain scored against the ground-truth labels;
* ``policies``: a skill's training rows and its regressed policy;
* ``replay``: the batched executor of regressed skills and the replay experiments;
* ``figures``: Figure 6, the demonstrations and the replayed paths;
* ``pipeline``: the stages in order, their outputs and the summary.

Domain facts (observation columns, skill letters, stopping conditions) come from ``envs.ubot``.
"""

from cst_torchrl.experiments.ubot.pipeline import run

__all__ = ["run"]
