"""What forcediff reads back from files it may not have written itself (checkpoints, exports):
the registry of ``_target_``\\ s a stored config may build (:mod:`~forcediff.stored.targets`),
what a stored config may cost before it is parsed (:mod:`~forcediff.stored.limits`), and the
content digest and error of a file that fails its checks (:mod:`~forcediff.stored.integrity`).

It imports nothing else of forcediff, so the policy's own file format
(:mod:`forcediff.model.export`) and the training checkpoints (:mod:`forcediff.workspace.checkpoint`)
both stand on it.
"""
