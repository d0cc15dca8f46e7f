# Denser highway: more vehicles, tighter spacing, four lanes (the rest as highway.yaml).
base: highway.yaml
name: highway-dense
variant: dense
lanes_count: 4
vehicles_count: 40
density: 1.5
ego_speed: 22.0
duration_s: 45.0
