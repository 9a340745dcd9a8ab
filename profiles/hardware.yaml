# Real hardware: Jetson / Raspberry Pi companion next to a PX4 or ArduPilot flight controller.
# The autopilot is on a UART (TELEM2 on PX4: set MAV_1_CONFIG=TELEM2, MAV_1_MODE=Onboard,
# SER_TEL2_BAUD=921600; ArduPilot: SERIAL2_PROTOCOL=2, SERIAL2_BAUD=921).
# The camera is a V4L2 device (/dev/video0); camera settings arrive with the perception issue.
name: hardware
autopilot:
  url: serial:/dev/ttyTHS1:921600
  odometry_rate_hz: 200
  heartbeat_timeout_s: 2.0
  connect_timeout_s: 600
  signing:
    key_file: /etc/flightd/signing.key   # chmod 600, owned by the flightd user
    unsigned: reject
operator:                          # flightctl --connect udpout:DRONE_IP:14560 --key operator.key
  enabled: true
  url: udpin:0.0.0.0:14560         # every interface: the operator's laptop on the radio / Wi-Fi link
  signing:
    key_file: /etc/flightd/operator.key  # chmod 600, owned by flightd; the console holds a copy
    unsigned: reject                 # nothing at all for a station without the key
servo:
  method: auto
  servo_instance: 9
  actuator_index: 1
control:
  auto_engage: false               # an operator engages (SIGUSR1 or the console)
  limits:
    max_accel_mps2: 2.0
    max_velocity_mps: 0.5
    max_tilt_deg: 20
log:
  json: true
