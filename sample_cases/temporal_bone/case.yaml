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
  robot_base:                      # found on this CT: the lateral cortex nearest the target's
    anchor: target                 #   centroid, its outward normal = base z, the base origin (the
    standoff_mm: 50.0              #   frame's mount) 50 mm out along it, so the frame's feet stand
    x_axis: [0.0, 1.0, 0.0]        #   on the bone; base x along image +y (posterior)
  gravity_direction: [0.866, 0.5, 0.0]   # supine, head turned 60 deg: the weight pushes mostly into
                                         #   the skull (that part is dropped)
errors: ../../configs/bone_attached_mastoidectomy.yaml
simulation:
  trials: 20000
  seed: 0
