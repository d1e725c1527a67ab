# dynamic: one frozen-flow layer (Taylor) moving at wind_speed_m_s, sampled at camera.frame_rate_hz.
defaults:
  - static
  - _self_
mode: dynamic
