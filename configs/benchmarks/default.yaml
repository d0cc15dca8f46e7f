# The default benchmark: every scenario, 50 training seeds and 20 held-out evaluation seeds each.
# Evaluation seeds start at 1000 so that growing the training split never reaches them.
name: default
description: all families; train seeds 0-49, held-out eval seeds 1000-1019 per scenario
splits:
  train:
    - {scenario: highway, seeds: {start: 0, count: 50}}
    - {scenario: highway-dense, seeds: {start: 0, count: 50}}
    - {scenario: merge, seeds: {start: 0, count: 50}}
    - {scenario: intersection-left, seeds: {start: 0, count: 50}}
    - {scenario: intersection-right, seeds: {start: 0, count: 50}}
    - {scenario: intersection-straight, seeds: {start: 0, count: 50}}
    - {scenario: roundabout, seeds: {start: 0, count: 50}}
    - {scenario: roundabout-left, seeds: {start: 0, count: 50}}
    - {scenario: roundabout-right, seeds: {start: 0, count: 50}}
  eval:
    - {scenario: highway, seeds: {start: 1000, count: 20}}
    - {scenario: highway-dense, seeds: {start: 1000, count: 20}}
    - {scenario: merge, seeds: {start: 1000, count: 20}}
    - {scenario: intersection-left, seeds: {start: 1000, count: 20}}
    - {scenario: intersection-right, seeds: {start: 1000, count: 20}}
    - {scenario: intersection-straight, seeds: {start: 1000, count: 20}}
    - {scenario: roundabout, seeds: {start: 1000, count: 20}}
    - {scenario: roundabout-left, seeds: {start: 1000, count: 20}}
    - {scenario: roundabout-right, seeds: {start: 1000, count: 20}}
