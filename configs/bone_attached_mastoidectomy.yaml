# Bone-attached mastoidectomy robot: the model-based error budget (Dillon et al. 2016).
#
# A 4-axis robot (three ball-screw linear stages + one harmonic-drive tilt axis carrying the
# spindle) on a positioning frame screwed to the skull, registered to the CT by bone-implanted
# fiducial screws. Sources: registration (fiducials + FLE, simulated rigid registration),
# image distortion (a rectified, characterised scanner), and the robot (kinematics, joint errors,
# calibration, deflection under the milling force with virtual joints, skull attachment).
#
# The seed's Table 1 values are lost: every value is a physically plausible choice with its
# rationale. Calibrated so that the simulated mean free-space tip error at mastoid targets is
# 0.3-0.5 mm (the published system measured <= 0.50 mm free space and 0.38 mm at the milled
# cavity border; Dillon et al., J Med Devices 2015); `margin errors CASE.yaml` prints the figures
# and tests/errormodels/test_presets.py checks them.
#
# Frames: image space = the CT's physical frame (LPS, mm). The patient's side is the case's
# `placement:` - the fiducials (sample_cases/temporal_bone/fiducials.mrk.json for the sample) and
# the robot base pose; the robot and its positioning frame below are in the robot base frame
# (z outward, away from the skull). The direction of gravity is the case's too
# (placement.gravity_direction): this file holds no patient coordinates.
calibration:                             # what the figures below reproduce (`margin plan` and
                                         # `margin errors` say where a case falls outside it)
  mean_error_mm: [0.30, 0.50]            # simulated mean free-space tip error at the structures
  reference: "Dillon et al., J Med Devices 2015: <= 0.50 mm free space, 0.38 mm at the cavity border"
  geometry: "mastoid targets 55-90 mm below the robot base within its 60 mm stage travel, 10-25 mm
    deep below four fiducial screws about 60 mm apart around the ear, where the registration's
    predicted TRE stays within 1.5x its minimum at the screws' centroid"
sources:
  - type: registration
    name: registration
                                         # fiducials: the case's placement.fiducials (four
                                         # titanium screws in the cortex around the ear, ~60 mm
                                         # apart so the mastoid lies near their centroid)
    fle_rms_mm: 0.35                     # RMS fiducial localisation error: automatic localisation
                                         # of the screw heads in a clinical CT with 0.3-0.4 mm
                                         # voxels plus their localisation by the robot's probe
    method: simulate                     # perturb, register (SVD), move every point: shared
  - type: image_distortion
    name: ct-distortion
    mode: rectified                      # the scanner was characterised with the sphere phantom
                                         # (`margin scanner`) and images are rectified by A_c
    characteristic_A:                    # A_c: ~0.1-0.2 % stretch, typical of clinical CT
      - [1.0012, 0.0002, -0.0001]
      - [0.0002, 0.9991, 0.0003]
      - [-0.0001, 0.0003, 1.0020]
    A_std:                               # scan-to-scan spread of A after rectification
      - [0.0003, 0.00015, 0.00015]
      - [0.00015, 0.0003, 0.00015]
      - [0.00015, 0.00015, 0.0004]       # z (table feed) a little worse
                                         # about the centroid of the case's placement.fiducials
  # The robot (D 3.3-3.4): joints, errors, compliance with virtual joints, tip force, and the
  # positioning frame with its bone screws. Joint units mm (prismatic) / deg (revolute); stiffness
  # N/mm for prismatic motion, N mm/rad for rotations (real and virtual joints).
  - type: robot
    name: robot

    # The robot base pose is the case's (placement.robot_base: the base origin = frame mount, about
    # 50 mm above the skull surface, base z pointing outward, away from the skull). Everything
    # below is in the base frame, so it follows the robot wherever the case places it.

    joints:
      - name: x                              # first linear stage (ball screw + planetary gearbox)
        type: prismatic
        axis: [1.0, 0.0, 0.0]                # along base x
        origin_mm: [0.0, 0.0, 0.0]           # stage zero at the base origin
        limits: [-30.0, 30.0]                # 60 mm stroke covers the 40 mm target cube with reserve
        backlash: 0.006                      # +-6 um: gearbox lash divided by the screw's reduction
        homing_std: 0.005                    # 5 um repeatability of end-stop homing + index pulse
        encoder_resolution: 0.001            # 1 um per count after the gear/lead reduction
        stiffness: 20000.0                   # 20 N/um axial: miniature ball screw + preloaded bearing
        virtual_stiffness: [1.5e7, 1.5e7, 1.5e7]  # N mm/rad = 15 N m/mrad moment stiffness (roll,
                                             # pitch, yaw) of a miniature profile-rail carriage
        origin_calibration_std_mm: 0.060     # 60 um: spread of a link offset over repeated CMM
                                             # calibrations, incl. thermal drift over an operation
                                             # calibrations (per axis)
        axis_calibration_std_rad: 1.0e-4     # 0.1 mrad: axis direction from CMM fits over the stroke
      - name: y                              # second linear stage, stacked on x
        type: prismatic
        axis: [0.0, 1.0, 0.0]                # along base y
        origin_mm: [0.0, 0.0, 20.0]          # 20 mm carriage stack height
        limits: [-30.0, 30.0]                # as x
        backlash: 0.006                      # as x
        homing_std: 0.005                    # as x
        encoder_resolution: 0.001            # as x
        stiffness: 20000.0                   # as x
        virtual_stiffness: [1.5e7, 1.5e7, 1.5e7]  # as x
        origin_calibration_std_mm: 0.060     # as x
        axis_calibration_std_rad: 1.0e-4     # as x
      - name: z                              # third linear stage: feed towards the skull
        type: prismatic
        axis: [0.0, 0.0, 1.0]                # along base z (outward)
        origin_mm: [0.0, 0.0, 20.0]          # 20 mm carriage stack height
        limits: [-40.0, 40.0]                # 80 mm stroke: tip 35-115 mm below the mount, i.e. from
                                             # 15 mm outside the bone to 65 mm deep with the frame's
                                             # feet on the bone (structures reaching out of the
                                             # skull, like the ear canal, stay reachable)
        backlash: 0.006                      # as x
        homing_std: 0.005                    # as x
        encoder_resolution: 0.001            # as x
        stiffness: 20000.0                   # as x
        virtual_stiffness: [1.5e7, 1.5e7, 1.5e7]  # as x
        origin_calibration_std_mm: 0.060     # as x
        axis_calibration_std_rad: 1.0e-4     # as x
      - name: tilt                           # rotary joint tilting the spindle (harmonic drive)
        type: revolute
        axis: [1.0, 0.0, 0.0]                # perpendicular to the spindle (which runs along -z)
        origin_mm: [0.0, 0.0, -20.0]         # axis 20 mm below the z carriage
        limits: [-30.0, 30.0]                # deg: +-30 deg spindle tilt
        backlash: 0.0                        # harmonic drives have (near) zero backlash (D 3.3)
        homing_std: 0.004                    # deg (70 urad): index-pulse homing of the output encoder
        encoder_resolution: 0.001            # deg per count at the output (17-bit encoder after gearing)
        stiffness: 1.0e6                     # N mm/rad = 1.0 kN m/rad: torsional stiffness of a size-8
                                             # harmonic drive incl. the flexspline (D 3.3)
        virtual_stiffness: 2.0e7             # N mm/rad about u_phi: tilting stiffness of the output
                                             # cross-roller bearing (~20 N m/mrad)
        origin_calibration_std_mm: 0.060     # as the stages
        axis_calibration_std_rad: 1.0e-4     # 0.1 mrad

    tool_tip_mm: [0.0, 0.0, -95.0]           # burr tip 95 mm from the tilt axis (spindle + burr)
    spindle_axis: [0.0, 0.0, -1.0]           # drill direction in the tool frame (towards the skull)
    tip_calibration_std_mm: 0.05             # 50 um: tool-length / burr-centre calibration per axis
    redundancy:                              # how the redundant (tilt) joint is set for a target:
      rule: fixed                            #   held at a fixed angle during the milling of one plan
      angle_deg: 0.0                         #   spindle along the base z axis (perpendicular to skull)
    async_control_mm: 0.015                  # per image axis: the controller's following-error
                                             # shutdown bound, uniform error within it (D 3.3)
    tip_force_n: 15.0                        # aggressive milling (4 mm/s, 1.6 mm depth; D ref. 28)
    safety_factor: 2.0                       # lower spindle speeds than the 80,000 rpm of ref. 28
    # force_from_density:                    # optional: scale the force by the CT density near the
    #   hu: [0.0, 1500.0]                    #   target (HU at which the factor is factor[0] / [1],
    #   factor: [0.3, 1.0]                   #   clamped outside): pneumatised mastoid needs less force
    #   radius_vox: 1                        #   mean HU over 3x3x3 voxels

    attachment:                              # positioning frame + bone screws (D 3.4.2, Fig. 6)
      frame: base                            # nodes, screw directions, com, skull normal: base frame
      mount_node: 0                          # the robot base is bolted to node 0
      nodes_mm:                              # base frame (z outward, away from the skull)
        - [0.0, 0.0, 0.0]                    # 0 mount (robot base origin)
        - [0.0, -40.0, 0.0]                  # 1-3 top ring, radius 40 mm around the mount
        - [-34.641, 20.0, 0.0]
        - [34.641, 20.0, 0.0]
        - [0.0, -55.0, -50.0]                # 4-6 feet on the skull surface (50 mm below the mount),
        - [-47.631, 27.5, -50.0]             #   radius 55 mm: legs splayed ~17 deg so the tripod
        - [47.631, 27.5, -50.0]              #   carries shear axially
      sections:
        spoke:                               # mount-to-ring arms: 12 x 8 mm aluminium bar
          E_mpa: 69000.0                     # 6061-T6 aluminium
          G_mpa: 26000.0
          rect_mm: [12.0, 8.0]
        ring:                                # ring members: 10 x 6 mm aluminium bar
          E_mpa: 69000.0
          G_mpa: 26000.0
          rect_mm: [10.0, 6.0]
        leg:                                 # legs: 8 mm round aluminium rod
          E_mpa: 69000.0
          G_mpa: 26000.0
          round_mm: 8.0
      beams:                                 # y_ref: the bar sections' local y axis (base frame)
        - {nodes: [0, 1], section: spoke, y_ref: [1.0, 0.0, 0.0]}
        - {nodes: [0, 2], section: spoke, y_ref: [0.0, -1.0, 0.0]}
        - {nodes: [0, 3], section: spoke, y_ref: [0.0, -1.0, 0.0]}
        - {nodes: [1, 2], section: ring, y_ref: [0.0, -1.0, 0.0]}
        - {nodes: [2, 3], section: ring, y_ref: [0.0, -1.0, 0.0]}
        - {nodes: [3, 1], section: ring, y_ref: [0.0, -1.0, 0.0]}
        - {nodes: [1, 4], section: leg, y_ref: [0.0, -1.0, 0.0]}
        - {nodes: [2, 5], section: leg, y_ref: [0.0, -1.0, 0.0]}
        - {nodes: [3, 6], section: leg, y_ref: [0.0, -1.0, 0.0]}
      screw:                                 # bone anchor screws (one per leg) and their hold in bone
        free_length_mm: 5.0                  # foot to the screw-bone interface (titanium beam)
        diameter_mm: 2.0                     # 2 mm titanium bone screw (bending section)
        E_mpa: 110000.0                      # Ti-6Al-4V
        # The screw-bone interface (springs between the screw and the bone, in the screw's axes).
        # Nominal values: Kobler et al., "Mechanical characterization of bone anchors used with a
        # bone-attached, parallel robot for skull surgery", Med Eng Phys 2015;37:460-468 (Dillon
        # et al. 2016, ref. 27: the anchors' axial stiffness in cadaver temporal bone); Dillon et
        # al. 2016 section 3.4.2 (torsion, fresh cadaver bone). Their tables are not in the seed
        # text and were not available offline, so each value below is a physically plausible
        # choice with its rationale, on the weak side, for a site to replace by its measurements.
        axial_stiffness_n_per_mm: 800.0      # along the screw (pull-out direction)
        lateral_stiffness_n_per_mm: 300.0    # across the screw: thread shear in 2-3 mm of cortex
        bending_stiffness_nmm_per_rad: 2000.0   # tilt of the screw in the cortex (~ k_lat l^2 for
                                             # a few mm of engaged thread and the far cortex)
        torsional_stiffness_nmm_per_rad: 500.0   # about the screw axis (Dillon et al.: cadaver tests)
      screws:                                # directions into the bone (continuing the legs)
        - {node: 4, direction: [0.0, -0.2873, -0.9578]}
        - {node: 5, direction: [-0.2489, 0.1437, -0.9578]}
        - {node: 6, direction: [0.2489, 0.1437, -0.9578]}
      stiffness_range: [0.75, 1.0]           # per trial, uniform: fixation in the OR weaker than in
                                             # the lab (Dillon et al. 2016, section 3.4.2)
      factor_mode: per_screw                 # each screw's axial, lateral and torsional factor drawn
                                             # separately; every trial's compliance solved exactly
      robot_mass_kg: 1.5                     # robot with spindle
                                             # gravity: the case's placement.gravity_direction (how
                                             # this patient lies on the table, in the CT's frame)
      skull_inward_normal: [0.0, 0.0, -1.0]  # base frame: into the skull; that weight component is
                                             # dropped (the legs cannot sink into the bone, D 14)
      robot_com_mm: [0.0, 0.0, 25.0]         # base frame: the centre of mass 25 mm above the mount
