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
errors: ../../configs/bone_attached_mastoidectomy.yaml
simulation:
  trials: 20000
  seed: 0
