"""Files on disk: CT and label images through SimpleITK (nibabel only checks NIfTI on reading),
and content hashes of inputs. May import margins.core."""
