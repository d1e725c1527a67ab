# Oracle integrator one frame late: a_t = a_{t-1} + gain (c_t - a_{t-1}), where c_t is the
# projection of the NCPA of the last observed frame t. gain = 1 commands c_t (fitting + delay).
name: fitting_delay
gain: 1.0
