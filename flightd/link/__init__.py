"""MAVLink link: transports, codec, signing, autopilot flavours and the connection manager."""
