"""The whole system: perception -> shared control -> safety -> robot, live or with the virtual operator."""
