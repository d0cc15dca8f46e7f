# Roundabout, ego leaves by the east exit (a right turn).
name: roundabout-right
family: roundabout
variant: right
target_speed: 9.0
destination: exr
route_length_m: 100.0
duration_s: 35.0
