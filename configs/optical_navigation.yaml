# Error budget of an optically tracked (navigated) drill: Haidegger's chain (H 1, 2, 22)
#   image -> patient -> reference base (DRB) -> camera -> tool body (markers) -> tip.
# One `navigation_chain` source (errormodels/navigation.py). Frame 0 is image space (the CT's
# physical frame, LPS, mm), targets around its origin; each transform maps its child frame into
# its parent; the tip is the origin of the last frame; the tool pose (camera_to_tool) is solved
# per target so the nominal tip lands on it. Noise per transform: a small rotation about the
# child frame's origin (deg, per axis std) and a translation (mm, per axis std) in the child
# frame's axes; `inverse: true` means the numbers describe the measured transform (camera ->
# reference, as the tracker reports it) and the chain uses its inverse.
sources:
  - type: navigation_chain
    name: optical_navigation
    moving: camera_to_tool              # the tracked tool moves; its pose follows the target
    transforms:
      - name: image_to_patient          # image-to-patient registration (fiducials / surface)
        rotation_deg: [0.0, 0.0, 0.0]   # patient frame axes = image axes after registration
        translation_mm: [0.0, -30.0, 40.0]   # patient frame at the fiducial centroid, ~50 mm
                                        # from the targets (registration pivots there)
        rotation_std_deg: 0.05          # residual rotation of a point-based registration
        translation_std_mm: 0.15        # per axis: ~0.26 mm RMS at the centroid (TRE-like)
        coupling: shared                # one registration for the whole procedure
      - name: patient_to_reference      # DRB clamped to the skull / head holder
        rotation_deg: [0.0, 30.0, 0.0]  # DRB tilted towards the camera
        translation_mm: [-80.0, -60.0, 80.0]  # DRB ~130 mm from the targets
        rotation_std_deg: 0.02          # micro-motion of the clamp during the procedure
        translation_std_mm: 0.05
        coupling: shared                # a clamp shift moves every later point alike
      - name: reference_to_camera       # tracker measurement of the DRB, inverted
        inverse: true                   # given as camera <- DRB (what the tracker reports)
        rotation_deg: [150.0, 0.0, 20.0]     # DRB seen face-on-ish by the camera
        translation_mm: [100.0, -50.0, 1500.0]   # DRB 1.5 m in front of the camera
        rotation_std_deg: 0.03          # marker-body orientation jitter (4 markers, ~50 mm span)
        translation_std_mm: [0.04, 0.04, 0.10]   # per axis of the DRB frame; depth-like axis worst
        coupling: per_point             # each tracking frame has fresh noise
      - name: camera_to_tool            # tracker measurement of the tool body (moving)
        rotation_deg: [160.0, 10.0, 0.0]     # tool markers facing the camera
        translation_mm: [0.0, 0.0, 1500.0]   # ignored: solved per target (the tool follows it)
        rotation_std_deg: 0.03          # as the DRB
        translation_std_mm: [0.04, 0.04, 0.10]
        coupling: per_point
      - name: tool_to_tip               # pivot calibration of the tip in the tool-body frame
        rotation_deg: [0.0, 0.0, 0.0]
        translation_mm: [0.0, 20.0, -180.0]  # burr tip 180 mm from the marker body
        rotation_std_deg: 0.0           # a point tip: the tip frame's rotation does not matter
        translation_std_mm: 0.08        # pivot-calibration residual per axis
        coupling: shared                # one calibration for the procedure
