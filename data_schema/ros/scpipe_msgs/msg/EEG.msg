# A chunk of EEG (0.2 s).

float64 stamp  # time since the session start [s]
float64 fs  # sampling rate [Hz]
string[] channels  # channel names, e.g. Fz, Cz
float64[] samples  # channel-major: all samples of channels[0], then channels[1] ...; stamp is the time of the first sample [uV]
