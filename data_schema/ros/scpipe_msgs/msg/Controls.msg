# The human driver's inputs at 50 Hz.

float64 stamp  # time since the session start [s]
float64 steering  # steering-wheel angle, positive left [rad]
float64 throttle  # pedal position in [0, 1] [dimensionless]
float64 brake  # pedal position in [0, 1] [dimensionless]
