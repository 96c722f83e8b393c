"""Evaluation of navigation agents (the paper's Table I) and rendering of rollouts (Fig. 5).

* :mod:`eval.metrics` -- the table's metrics, from the achieved probe pose;
* :mod:`eval.policy` -- baselines and checkpoint policies as the evaluation uses them;
* :mod:`eval.evaluate` -- ``python -m eval.evaluate``: the protocol, Markdown + JSON;
* :mod:`eval.panels` -- the panels of the paper's Fig. 5 (3-D view, image, confidence,
  top-view trajectory) drawn headless with matplotlib;
* :mod:`eval.render` -- ``python -m eval.render``: a rollout as mp4 / GIF / contact sheet.
"""
