# flightd sim scenario: the scene calibrated against the thesis's detector evaluation (Table 4.1).
# Everything not given here keeps its default (profiles/scenarios/default.yaml); only `scene:` differs.
# tools/evaluate_detectors.py uses this file by default; `flightd sim --scenario` flies in it too.
#
# With the thesis blob parameters (Table A.1) the simulated true-positive rate at ~1 / 2 / 3 m lands
# near the thesis's 89.7 / 81.8 / 46.2 % and the outliers per true detection near ~8.5 (see the tool's
# docstring for the hand-held motion model that goes with it). What is modelled, and why:
#
# - hole rim: a 1 mm darker ring round the 8 mm hole on the block face: the printed chamfer / elephant
#   foot, shaded, and scuffed by the peg. It makes the dark spot ~10 mm across, ~4 px at 3 m:
#   right at Table A.1's 12 px^2 area limit, so the far rate is ~half (thesis 46 %), not zero.
# - hole side wall: white print, lit by room light near the opening and dark deep down (graded with
#   depth). Seen off-axis the bright upper wall eats into the dark spot, so the blob dies beyond
#   ~30-40 deg viewing angle (thesis: angled 21 %).
# - distractors: a used lab whiteboard and wall: many small marker dots and specks, concrete plug
#   remnants and empty screw holes, some motion-capture markers (thesis Fig. 4.2). Their density and
#   size spread set the outliers: ~3 detectable look-alikes per m^2 at 1-2 m, fewer at 3 m where
#   the small ones fall below the area limit.

name: thesis_eval

scene:
  targets:
    - rim_width_m: 0.001             # chamfer / wear ring round the hole
      rim_albedo: 0.35
      hole_wall_albedo: 0.12         # side wall deep down (bottom: hole_albedo 0.05)
      hole_wall_opening_albedo: 0.8  # side wall at the opening: lit white print
  distractors:
    dark_dots:                       # marker dots, specks, dirt
      density_per_m2: 2.5
      diameter_m: [0.0015, 0.01]
    markers:                         # motion-capture markers
      density_per_m2: 0.4
    plug_remnants:                   # concrete wall-plug remnants
      density_per_m2: 1.2
    screw_holes:
      density_per_m2: 1.0
