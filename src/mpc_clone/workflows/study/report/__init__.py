"""The study's report: docs/RESULTS.md and its figures, beside the paper's numbers.

* :mod:`.document` :func:`write_report`: records from MLflow (:mod:`..collect`), sections, figures;
* :mod:`.provenance` the head: machine, commit, wall time, data, budget, the ``--runs 5`` estimate;
* :mod:`.fmt` numbers and Markdown tables; :mod:`.stats` means, spreads and intervals over runs;
* one module per section, each a function of plain records that returns its Markdown:
  :mod:`.table1` (scikit-learn baselines), :mod:`.table2` (MSE vs MAE), :mod:`.table3` (the 12
  configs, Fig. 7, the recipe, the observation modes), :mod:`.fig5` (scale), :mod:`.fig8` (closed
  loop per tier), :mod:`.headline` (MLP_Deep against the paper, the stateful GRU), :mod:`.fig9`
  (latency), :mod:`.fidelity` (BC, DART, DAgger, the composed policy);
* :mod:`.notes` the closing prose.
"""

from mpc_clone.workflows.study.report.document import write_report

__all__ = ["write_report"]
