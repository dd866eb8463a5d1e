"""Evaluation analysis: failed reactions (:mod:`.reactions`), statistics (:mod:`.stats`),
the outcome table (:mod:`.tables`), force–motion heatmaps (:mod:`.heatmaps`), modality
influence (:mod:`.influence`) and evaluation records (:mod:`.records`)."""

from forcediff.analysis.reactions import (
                                          MIN_REACTION_DISPLACEMENT,
                                          REACTION_STEPS,
                                          count_failed_reactions,
                                          displacement_next,
                                          failed_reactions,
)

__all__ = ["MIN_REACTION_DISPLACEMENT", "REACTION_STEPS", "count_failed_reactions", "displacement_next",
           "failed_reactions"]
