# A bone-attached robot on a vertebra, on a real CT (TotalSegmentator's example in ../shared/data,
# 3 mm voxels, not copied into the repository): a left transpedicular drill path in L1
# (pedicle_target.nii.gz) with margins around the spinal cord and the aorta, planned with the very
# preset of the mastoidectomy robot. No coordinate is written by hand but gravity: the fiducials
# are screws on the labelled vertebrae (make_case.py), the robot base is found on the bone surface.
# The preset was calibrated for the mastoid, not for this geometry: the plan says so.
name: spine-L1-pedicle
image: ../../../shared/data/totalsegmentator_example/ct.nii.gz
labels: ../../../shared/data/totalsegmentator_example/labels.nii.gz
structures:
  - name: spinal_cord
    label: 79
    preservation: 0.999
  - name: aorta
    label: 52
    preservation: 0.99
target:
  file: pedicle_target.nii.gz
placement:
  fiducials: fiducials.mrk.json    # T12 and L2 spinous processes, L1 transverse processes
  robot_base:                      # the posterior bone surface nearest the drill path, 50 mm out
    anchor: target
    standoff_mm: 50.0
    outward: [0.0, 1.0, 0.0]       # posterior (LPS +y): the patient lies prone
    normal_from: outward           # 3 mm voxels on a lamina fit no plane: base z = posterior
    normal_radius_mm: 6.0          # the lamina above the drill path, not the spinous process
  gravity_direction: [0.0, -1.0, 0.0]   # prone: gravity points anterior (LPS -y)
errors: ../../configs/bone_attached_mastoidectomy.yaml
simulation:
  trials: 20000
  seed: 0
  region: target                   # only the drill path is drilled: the robot reaches it, not the aorta
