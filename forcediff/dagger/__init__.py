"""On-policy correction (DAgger) with the operator as the labeller: the β-mixture rollout agent
(:mod:`forcediff.dagger.mixture`) and the resumable rounds (:mod:`forcediff.dagger.rounds`)."""
