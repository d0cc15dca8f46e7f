# Three-lane highway with IDM/MOBIL traffic; the route keeps the ego's starting lane.
name: highway
family: highway
lanes_count: 3
vehicles_count: 20
density: 1.0
ego_speed: 25.0
target_speed: 25.0
route_length_m: 400.0
duration_s: 40.0
