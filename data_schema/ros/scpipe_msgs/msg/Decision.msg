# One AV decision at 10 Hz.

float64 stamp  # time since the session start [s]
string algorithm  # sc, nosc or rss
string decision  # yield, go or aeb
float64 accel_cmd  # commanded acceleration [m/s^2]
float64 visibility  # F(theta) of the AV at the present positions [dimensionless]
string rule  # RSS: the rule that held (or Dangerous); empty for the game
float64[] u_av  # U_AV for (AV,HV) = (Y,Y), (Y,N), (N,Y), (N,N); empty for RSS [dimensionless]
float64[] u_hv  # U_HV in the same order; empty for RSS [dimensionless]
