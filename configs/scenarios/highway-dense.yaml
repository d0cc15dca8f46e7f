# Denser highway: more vehicles, tighter spacing, four lanes.
name: highway-dense
family: highway
variant: dense
lanes_count: 4
vehicles_count: 40
density: 1.5
ego_speed: 22.0
target_speed: 25.0
route_length_m: 400.0
duration_s: 45.0
