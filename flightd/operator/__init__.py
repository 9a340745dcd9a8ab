"""The daemon as a MAVLink component on its own operator link: PARAM protocol for the profile's
tunable values, COMMAND_LONG operator commands, HEARTBEAT / STATUSTEXT / telemetry.

`params` and `commands` are pure cores; `server` is the async shell that owns the link.
"""
