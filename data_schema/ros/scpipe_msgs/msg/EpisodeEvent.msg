# Protocol markers; ingest cuts recordings into episodes at these.

float64 stamp  # time since the session start [s]
string session_id  # recording session
string subject_id  # subject driving the HV
int32 episode_index  # 0-based index of the interaction in the session
string algorithm  # sc, nosc or rss
float64 speed_limit_kmh  # speed limit of the block [km/h]
string kind  # spawn, switch_on, end or done
