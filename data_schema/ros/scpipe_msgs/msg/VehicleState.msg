# State of one vehicle at 50 Hz.

float64 stamp  # time since the session start [s]
float64 x  # front-bumper centre, intersection frame [m]
float64 y  # front-bumper centre, intersection frame [m]
float64 heading  # counter-clockwise from +x [rad]
float64 speed  # longitudinal speed, >= 0 [m/s]
float64 accel  # longitudinal acceleration [m/s^2]
