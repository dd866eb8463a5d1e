# guard=on: the gentleness guard filters every action (forcediff/guard.py, docs/evaluation.md)
enabled: true
