# Smoke test: one episode per family and split (cap the steps in the consumer for a quick run); val (seeds 500)
# for choices made by driving, as in the default benchmark.
name: smoke
description: one train, one val and one eval episode per family
splits:
  train:
    - {scenario: highway, seeds: [0]}
    - {scenario: merge, seeds: [0]}
    - {scenario: intersection-left, seeds: [0]}
    - {scenario: intersection-right, seeds: [0]}
    - {scenario: intersection-straight, seeds: [0]}
    - {scenario: roundabout, seeds: [0]}
  val:
    - {scenario: highway, seeds: [500]}
    - {scenario: merge, seeds: [500]}
    - {scenario: intersection-left, seeds: [500]}
    - {scenario: intersection-right, seeds: [500]}
    - {scenario: intersection-straight, seeds: [500]}
    - {scenario: roundabout, seeds: [500]}
  eval:
    - {scenario: highway, seeds: [1000]}
    - {scenario: merge, seeds: [1000]}
    - {scenario: intersection-left, seeds: [1000]}
    - {scenario: intersection-right, seeds: [1000]}
    - {scenario: intersection-straight, seeds: [1000]}
    - {scenario: roundabout, seeds: [1000]}
