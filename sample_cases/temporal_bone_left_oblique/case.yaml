# Another patient for the same budget preset: a left ear, its CT stored with an oblique direction
# matrix and the anatomy ~320 mm from the image origin (make_case.py). Nothing here is a
# coordinate but gravity: the fiducial screws are found in the label map, the robot base on the
# bone surface.
name: left-temporal-bone-oblique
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
  fiducials:                       # the four screw heads segmented in the label map
    label: 6
    count: 4
    min_voxels: 100
  robot_base:                      # the lateral cortex nearest the target, 50 mm out along its
    anchor: target                 #   normal (the frame's feet on the bone)
    standoff_mm: 50.0
  gravity_direction: [-0.9703, 0.1818, -0.1598]   # supine, head turned: mostly into the skull
errors: ../../configs/bone_attached_mastoidectomy.yaml
simulation:
  trials: 20000
  seed: 0
