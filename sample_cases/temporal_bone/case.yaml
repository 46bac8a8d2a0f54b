name: temporal-bone-phantom
image: ct.nii.gz
labels: labels.nii.gz
structures:
  - name: facial_nerve
    label: 2
    preservation: 0.999
  - name: chorda_tympani
    label: 3
    preservation: 0.99
  - name: sigmoid_sinus
    label: 4
    preservation: 0.99
  - name: external_auditory_canal
    label: 5
    preservation: 0.95
target:
  label: 1
placement:
  fiducials: fiducials.mrk.json    # the registration's fiducial screws (a 3D Slicer point list, LPS)
  robot_base:                      # the robot base (= frame mount) in image space, 50 mm above the
    origin_mm: [-75.0, 0.0, 0.0]   #   skull surface (x = -25), lateral of the mastoid
    axes:                          # base x = image +y (posterior), y = image -z (inferior),
      - [0.0, 1.0, 0.0]            #   z = image -x (outward, away from the skull)
      - [0.0, 0.0, -1.0]
      - [-1.0, 0.0, 0.0]
  gravity_direction: [0.866, 0.5, 0.0]   # supine, head turned 60 deg: the weight pushes mostly into
                                         #   the skull (that part is dropped)
errors: ../../configs/bone_attached_mastoidectomy.yaml
simulation:
  trials: 20000
  seed: 0
