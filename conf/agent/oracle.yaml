# The oracle (forcediff/sim/expert.py, ScriptedExpert): plans with the simulator's true state and
# its lookahead. An upper bound, and the demonstrator of the studies before the operator.
_target_: forcediff.sim.expert.ScriptedExpert
