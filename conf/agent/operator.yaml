# The operator (forcediff/operator/agent.py): decides only from what the paper's teleoperator saw
# (the policy's observations and the excessive-force image) and fixed task knowledge.
_target_: forcediff.operator.agent.OperatorAgent
