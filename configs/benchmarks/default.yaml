# The default benchmark: every scenario, 50 training seeds and 20 held-out evaluation seeds each.
# Evaluation seeds start at 1000 so that growing the training split never reaches them. The val split (seeds
# 500-519) is for choices made by driving, e.g. which of a run's kept checkpoints to keep, so that the eval
# split stays unseen by every choice.
name: default
description: all families; train seeds 0-49, val seeds 500-519 (choosing by driving), held-out eval seeds 1000-1019 per scenario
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
  val:
    - {scenario: highway, seeds: {start: 500, count: 20}}
    - {scenario: highway-dense, seeds: {start: 500, count: 20}}
    - {scenario: merge, seeds: {start: 500, count: 20}}
    - {scenario: intersection-left, seeds: {start: 500, count: 20}}
    - {scenario: intersection-right, seeds: {start: 500, count: 20}}
    - {scenario: intersection-straight, seeds: {start: 500, count: 20}}
    - {scenario: roundabout, seeds: {start: 500, count: 20}}
    - {scenario: roundabout-left, seeds: {start: 500, count: 20}}
    - {scenario: roundabout-right, seeds: {start: 500, count: 20}}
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
