# Minimally invasive cochlear access on a 0.1 mm phantom of a right temporal bone (make_case.py):
# one 1.5 mm tunnel from the mastoid surface through the 2.5 mm facial recess to the round window,
# with a patient-customised drill guide's budget. Run `margin trajectory` on it (README): the
# tunnel's certified risk per structure, and the search for a safer entry. points.mrk.json names
# the round window and two entries; fiducials.mrk.json holds the guide's three bone markers.
name: cochlear-access-phantom
image: ct.nii.gz
labels: labels.nii.gz
structures:
  - name: facial_nerve
    label: 2
    preservation: 0.999
  - name: chorda_tympani
    label: 3
    preservation: 0.95             # its loss changes taste, not function: often accepted
  - name: ossicles
    label: 4
    preservation: 0.99
  - name: external_auditory_canal
    label: 5
    preservation: 0.99
placement:
  fiducials: fiducials.mrk.json
errors: ../../configs/drill_guide_cochlear_access.yaml
simulation:
  trials: 10000
  seed: 0
