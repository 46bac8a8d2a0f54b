# Lumped Gaussian error budget of a bone-attached mastoidectomy robot (the sample case's budget).
#
# A simple stand-in for the model-based budget (configs/bone_attached_mastoidectomy.yaml): the
# errors measured elsewhere, lumped into a shared part (one draw per trial: registration, scanner
# distortion, calibration, attachment - they move every point of a trial alike) and a per-point
# part (fresh for every targeted voxel: backlash, encoder rounding, deflection under the cutting
# force). Sized so that the mean free-space tip error is about 0.38 mm, in the range the published
# system measured (mean <= 0.50 mm free space, 0.38 mm at the milled cavity border; Dillon et al.
# 2015). Axes are the CT's physical frame (LPS, mm); z (the drilling direction of the sample
# phantom) carries the largest share, as registration error is largest along the axis of least
# fiducial spread.
sources:
  - type: gaussian
    name: setup (registration + distortion + calibration)
    sigma_mm: [0.20, 0.20, 0.28]   # shared per trial
    coupling: shared
  - type: gaussian
    name: deflection and joint play
    sigma_mm: 0.05                 # fresh for every point
    coupling: per_point
  - type: uniform
    name: encoder rounding
    half_width_mm: 0.01            # +-10 um at the tip, fresh for every point
    coupling: per_point
