# Error budget of a patient-customised drill guide for minimally invasive cochlear access: a
# frame made for the patient from the CT, mounted on three bone-implanted markers around the ear,
# whose bushing aims a 1.5 mm drill through the facial recess at the round window (the approach of
# Labadie et al. and of Noble et al., Int J Med Robot 2010). About 0.3 mm of error at the target,
# mostly shared: every point of the tunnel moves with the one registration and the one frame.
#
#   marker localisation -> registration: the markers found in the CT and on the patient; each trial
#       perturbs them by FLE and moves every point by the resulting rigid transform (rotation about
#       the markers' centroid, so the error grows with the distance from it);
#   guide fabrication and mounting: the printed frame's legs and the bushing's seat, one offset per
#       frame (shared);
#   drill deflection and bushing play: the bit's flex and the clearance in the bushing, fresh for
#       every point of the tunnel.
#
# The positions come from the case (placement.fiducials); nothing here is a patient coordinate.
# The sizes are plausible choices to be replaced by a measured guide's (the issue asks for about
# 0.3 mm at the target, mostly shared); the calibration block below is what `margin plan`,
# `margin errors` and `margin trajectory` check them against.
calibration:
  mean_error_mm: [0.25, 0.40]            # simulated mean tip error at the structures
  reference: "issue 17: about 0.3 mm positioning error at the target, mostly shared"
  geometry: "targets 25-35 mm medial of the lateral skull surface, inside the triangle of three
    bone-implanted markers about 50 mm apart around the ear"
sources:
  - type: registration
    name: marker localisation (registration)
    fle_rms_mm: 0.20                     # RMS FLE of bone-implanted markers in a 0.1-0.3 mm CT
    method: simulate                     # perturb, register, move every point: shared
  - type: gaussian
    name: guide fabrication and mounting
    sigma_mm: 0.14                       # per axis, one draw per frame (shared)
    coupling: shared
  - type: gaussian
    name: drill deflection and bushing play
    sigma_mm: 0.04                       # per axis, fresh for every point
    coupling: per_point
