"""Control: limits, the scripted plan, the control-loop core and its async task."""
