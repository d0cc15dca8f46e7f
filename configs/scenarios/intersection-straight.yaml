# Four-way intersection (right of way to the crossing road), ego turns straight; spawned IDM traffic.
name: intersection-straight
family: intersection-straight
target_speed: 9.0
vehicles_count: 10
spawn_probability: 0.6
route_length_m: 90.0
duration_s: 45.0
stuck_s: 30.0
