# Roundabout, ego leaves by the west exit (a left turn).
name: roundabout-left
family: roundabout
variant: left
target_speed: 9.0
destination: wxr
route_length_m: 160.0
duration_s: 40.0
