"""Evaluate trained policies on unseen scenes: ``python eval.py checkpoint=PATH n_scenes=40 out=DIR``.

PATH is a ``.pt`` training checkpoint or an exported policy folder (``config.json`` +
``model.safetensors``, written by ``forcediff.save_policy`` or as ``checkpoints/best/``).

Several at once (same scenes, one summary each, a combined table)::

    python eval.py 'checkpoints=[runs/a/checkpoints/latest.pt,runs/b/checkpoints/latest.pt]' out=DIR

Writes DIR/summary.json (n, success, timeout, excessive_force, fault, success_time_mean,
success_time_sem, failed_reactions, ...), per-episode records in DIR/episodes/, videos of the
first episodes, the outcome table (table.md / table.csv) and force–motion heatmaps. The same
command is installed as ``forcediff-eval``. Settings: conf/eval.yaml; the driver is
forcediff/workspace/evaluate.py.
"""

from forcediff.cli.eval import main

if __name__ == "__main__":
    main()
