# Two-lane roundabout, ego enters from the south and leaves north (straight); ring traffic has priority.
name: roundabout
family: roundabout
target_speed: 9.0
destination: nxr
route_length_m: 130.0
duration_s: 35.0
