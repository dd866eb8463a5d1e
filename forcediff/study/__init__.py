"""The studies this library runs, as importable pieces: the paper's force ablation study
(:mod:`forcediff.study.ablation`) and the comparisons beyond the paper
(:mod:`forcediff.study.beyond`), their settings (:mod:`forcediff.study.config`,
``conf/study/*.yaml``), stage selection, resume, archive, stages and reports."""
