# Water-vapour NCPA (paper Sec. 2.4): von Karman screen, piston removed.
# static: an independent screen for each episode, constant during the episode.
mode: static
# Fried parameter in metres, given at r0_wavelength_m.
r0_m: 95.0
r0_wavelength_m: 11.0e-6
# Outer scale in metres.
L0_m: 500.0
# Wind speed (m/s) and direction (degrees from +x) of the frozen-flow layer (dynamic only).
wind_speed_m_s: 10.0
wind_direction_deg: 0.0
# Oversampling of HCIPy's FFT screen generator (2 loses the low orders of L0 = 500 m; use 16).
oversampling: 16
# If set, each screen is rescaled to this piston-removed RMS OPD in nm (paper quotes 266 nm;
# its own r0 and L0 give ~500 nm). null keeps the physical amplitude.
target_rms_nm: null
