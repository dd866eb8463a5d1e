# The scripted expert (forcediff/sim/expert.py): plays the paper's teleoperator in simulation.
_target_: forcediff.sim.expert.ScriptedExpert
