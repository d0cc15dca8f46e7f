# Highway with an on-ramp: a vehicle merges into the ego's lane; the route runs past the ramp.
name: merge
family: merge
ego_speed: 25.0
target_speed: 25.0
destination: d
route_length_m: 380.0
duration_s: 30.0
