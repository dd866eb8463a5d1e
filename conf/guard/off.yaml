# guard=off (default): actions go to the robot as the policy commands them
enabled: false
