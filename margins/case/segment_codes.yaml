# The SNOMED CT concepts margins.seg.dcm codes structure segments by (SegmentedPropertyType).
#
# A structure whose name matches an entry's `name` or one of its `synonyms` - compared ignoring
# case and treating '_', '-' and spaces alike ("Facial-Nerve" = "facial nerve" = "facial_nerve") -
# gets that entry's `type` (and `category`, default SCT 91723000 "Anatomical Structure", DICOM
# CID 7150); any other keeps the generic SCT 123037004 "Body structure". Every code below is taken
# from DICOM PS3.16's context groups: as pydicom ships them (pydicom.sr.codedict; `source` names
# the group (CID) and pydicom's keyword), or, for the ear's parts pydicom 3.0 lacks, CID 4028
# "Craniofacial Anatomic Region" (version 20250908) as the standard lists it. tests/outputs/
# test_segment_codes.py checks each code and meaning against pydicom's dictionary or that list.
# Structures with no concept in the standard's groups are left out on purpose (chorda tympani,
# sigmoid sinus, jugular bulb): a case's own table (`segment_codes:` in the case file, this format)
# adds or overrides entries.
codes:
  - name: facial_nerve
    synonyms: [cranial nerve VII, CN VII, CN7]
    type: {scheme: SCT, value: "56052001", meaning: facial nerve}
    source: DICOM PS3.16 CID 7706 Cranial Nerve (pydicom codes.SCT.FacialNerve)
  - name: vestibulocochlear_nerve
    synonyms: [cranial nerve VIII, CN VIII, CN8]
    type: {scheme: SCT, value: "8598002", meaning: vestibulocochlear nerve}
    source: DICOM PS3.16 CID 7706 Cranial Nerve (pydicom codes.SCT.VestibulocochlearNerve)
  - name: external_auditory_canal
    synonyms: [external auditory meatus, external acoustic meatus, ear canal, EAC]
    type: {scheme: SCT, value: "84301002", meaning: External auditory canal}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.ExternalAuditoryCanal)
  - name: internal_auditory_canal
    synonyms: [IAC]
    type: {scheme: SCT, value: "361078006", meaning: Internal Auditory Canal}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.InternalAuditoryCanal)
  - name: middle_ear
    type: {scheme: SCT, value: "25342003", meaning: Middle ear}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.MiddleEar)
  - name: auditory_ossicle
    synonyms: [ossicles, auditory ossicles, ossicular chain, ossicle]
    type: {scheme: SCT, value: "41845008", meaning: Auditory ossicle}
    source: DICOM PS3.16 CID 4028 Craniofacial Anatomic Region (version 20250908; not in pydicom 3.0)
  - name: malleus
    type: {scheme: SCT, value: "34080009", meaning: Malleus}
    source: DICOM PS3.16 CID 4028 Craniofacial Anatomic Region (version 20250908; not in pydicom 3.0)
  - name: incus
    type: {scheme: SCT, value: "35395007", meaning: Incus}
    source: DICOM PS3.16 CID 4028 Craniofacial Anatomic Region (version 20250908; not in pydicom 3.0)
  - name: stapes
    type: {scheme: SCT, value: "22718006", meaning: Stapes}
    source: DICOM PS3.16 CID 4028 Craniofacial Anatomic Region (version 20250908; not in pydicom 3.0)
  - name: cochlea
    type: {scheme: SCT, value: "80169004", meaning: Cochlea}
    source: DICOM PS3.16 CID 4028 Craniofacial Anatomic Region (version 20250908; not in pydicom 3.0)
  - name: semicircular_canal
    synonyms: [semicircular canals, SCC]
    type: {scheme: SCT, value: "279726004", meaning: Semicircular canal}
    source: DICOM PS3.16 CID 4028 Craniofacial Anatomic Region (version 20250908; not in pydicom 3.0)
  - name: tympanic_cavity
    type: {scheme: SCT, value: "51837005", meaning: Tympanic cavity}
    source: DICOM PS3.16 CID 4028 Craniofacial Anatomic Region (version 20250908; not in pydicom 3.0)
  - name: tympanic_membrane
    synonyms: [eardrum]
    type: {scheme: SCT, value: "42859004", meaning: Tympanic membrane}
    source: DICOM PS3.16 CID 4028 Craniofacial Anatomic Region (version 20250908; not in pydicom 3.0)
  - name: inner_ear
    type: {scheme: SCT, value: "22945000", meaning: Inner ear}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.InnerEar)
  - name: pharyngotympanic_tube
    synonyms: [eustachian tube, auditory tube]
    type: {scheme: SCT, value: "91207004", meaning: pharyngotympanic tube}
    source: DICOM PS3.16 CID 8134 Anatomic Structure (pydicom codes.SCT.PharyngotympanicTube)
  - name: temporal_bone
    type: {scheme: SCT, value: "60911003", meaning: Temporal Bone}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.TemporalBone)
  - name: mastoid_bone
    synonyms: [mastoid]
    type: {scheme: SCT, value: "59066005", meaning: Mastoid bone}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.MastoidBone)
  - name: temporomandibular_joint
    synonyms: [TMJ]
    type: {scheme: SCT, value: "53620006", meaning: Temporomandibular joint}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.TemporomandibularJoint)
  - name: parotid_gland
    synonyms: [parotid]
    type: {scheme: SCT, value: "45289007", meaning: Parotid gland}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.ParotidGland)
  - name: internal_carotid_artery
    synonyms: [ICA]
    type: {scheme: SCT, value: "86117002", meaning: Internal carotid artery}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.InternalCarotidArtery)
  - name: common_carotid_artery
    synonyms: [CCA]
    type: {scheme: SCT, value: "32062004", meaning: Common carotid artery}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.CommonCarotidArtery)
  - name: external_carotid_artery
    synonyms: [ECA]
    type: {scheme: SCT, value: "22286001", meaning: External carotid artery}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.ExternalCarotidArtery)
  - name: internal_jugular_vein
    synonyms: [IJV]
    type: {scheme: SCT, value: "12123001", meaning: Internal jugular vein}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.InternalJugularVein)
  - name: vertebral_artery
    type: {scheme: SCT, value: "85234005", meaning: Vertebral artery}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.VertebralArtery)
  - name: basilar_artery
    type: {scheme: SCT, value: "59011009", meaning: Basilar artery}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.BasilarArtery)
  - name: optic_nerve
    synonyms: [cranial nerve II, CN II, CN2]
    type: {scheme: SCT, value: "18234004", meaning: optic nerve}
    source: DICOM PS3.16 CID 7706 Cranial Nerve (pydicom codes.SCT.OpticNerve)
  - name: oculomotor_nerve
    synonyms: [cranial nerve III, CN III, CN3]
    type: {scheme: SCT, value: "56193007", meaning: oculomotor nerve}
    source: DICOM PS3.16 CID 7706 Cranial Nerve (pydicom codes.SCT.OculomotorNerve)
  - name: trochlear_nerve
    synonyms: [cranial nerve IV, CN IV, CN4]
    type: {scheme: SCT, value: "39322007", meaning: trochlear nerve}
    source: DICOM PS3.16 CID 7706 Cranial Nerve (pydicom codes.SCT.TrochlearNerve)
  - name: trigeminal_nerve
    synonyms: [cranial nerve V, CN V, CN5]
    type: {scheme: SCT, value: "27612005", meaning: trigeminal nerve}
    source: DICOM PS3.16 CID 7706 Cranial Nerve (pydicom codes.SCT.TrigeminalNerve)
  - name: abducens_nerve
    synonyms: [cranial nerve VI, CN VI, CN6]
    type: {scheme: SCT, value: "80622005", meaning: abducens nerve}
    source: DICOM PS3.16 CID 7706 Cranial Nerve (pydicom codes.SCT.AbducensNerve)
  - name: glossopharyngeal_nerve
    synonyms: [cranial nerve IX, CN IX, CN9]
    type: {scheme: SCT, value: "21161002", meaning: glossopharyngeal nerve}
    source: DICOM PS3.16 CID 7706 Cranial Nerve (pydicom codes.SCT.GlossopharyngealNerve)
  - name: vagus_nerve
    synonyms: [cranial nerve X, CN X, CN10]
    type: {scheme: SCT, value: "88882009", meaning: Vagus nerve}
    source: DICOM PS3.16 CID 7706 Cranial Nerve (pydicom codes.SCT.VagusNerve)
  - name: accessory_nerve
    synonyms: [cranial nerve XI, CN XI, CN11]
    type: {scheme: SCT, value: "15119000", meaning: accessory nerve}
    source: DICOM PS3.16 CID 7706 Cranial Nerve (pydicom codes.SCT.AccessoryNerve)
  - name: hypoglossal_nerve
    synonyms: [cranial nerve XII, CN XII, CN12]
    type: {scheme: SCT, value: "37899009", meaning: hypoglossal nerve}
    source: DICOM PS3.16 CID 7706 Cranial Nerve (pydicom codes.SCT.HypoglossalNerve)
  - name: dura_mater
    synonyms: [dura]
    type: {scheme: SCT, value: "18545000", meaning: Dura mater}
    source: DICOM PS3.16 CID 7153 CNS Segmentation Type (pydicom codes.SCT.DuraMater)
  - name: brain
    type: {scheme: SCT, value: "12738006", meaning: Brain}
    source: DICOM PS3.16 CID 7153 CNS Segmentation Type (pydicom codes.SCT.Brain)
  - name: brainstem
    synonyms: [brain stem]
    type: {scheme: SCT, value: "119238007", meaning: Brain Stem}
    source: DICOM PS3.16 CID 7153 CNS Segmentation Type (pydicom codes.SCT.BrainStem)
  - name: cerebellum
    type: {scheme: SCT, value: "113305005", meaning: Cerebellum}
    source: DICOM PS3.16 CID 7153 CNS Segmentation Type (pydicom codes.SCT.Cerebellum)
  - name: temporal_lobe
    type: {scheme: SCT, value: "78277001", meaning: Temporal lobe}
    source: DICOM PS3.16 CID 7153 CNS Segmentation Type (pydicom codes.SCT.TemporalLobe)
  - name: pituitary
    synonyms: [pituitary gland]
    type: {scheme: SCT, value: "56329008", meaning: Pituitary}
    source: DICOM PS3.16 CID 7153 CNS Segmentation Type (pydicom codes.SCT.Pituitary)
  - name: cerebrospinal_fluid
    synonyms: [CSF]
    type: {scheme: SCT, value: "65216001", meaning: Cerebrospinal Fluid}
    source: DICOM PS3.16 CID 7153 CNS Segmentation Type (pydicom codes.SCT.CerebrospinalFluid)
  - name: subarachnoid_space
    type: {scheme: SCT, value: "35951006", meaning: Subarachnoid space}
    source: DICOM PS3.16 CID 7153 CNS Segmentation Type (pydicom codes.SCT.SubarachnoidSpace)
  - name: skull
    synonyms: [cranium]
    type: {scheme: SCT, value: "89546000", meaning: Skull}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.Skull)
  - name: sphenoid_bone
    type: {scheme: SCT, value: "73117003", meaning: Sphenoid bone}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.SphenoidBone)
  - name: occipital_bone
    type: {scheme: SCT, value: "31640002", meaning: Occipital bone}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.OccipitalBone)
  - name: spinal_cord
    type: {scheme: SCT, value: "2748008", meaning: Spinal cord}
    source: DICOM PS3.16 CID 7153 CNS Segmentation Type (pydicom codes.SCT.SpinalCord)
  - name: vertebral_canal
    synonyms: [spinal canal]
    type: {scheme: SCT, value: "61853006", meaning: Vertebral canal}
    source: DICOM PS3.16 CID 8134 Anatomic Structure (pydicom codes.SCT.VertebralCanal)
  - name: spine
    synonyms: [vertebral column, spinal column]
    type: {scheme: SCT, value: "421060004", meaning: Spine}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.Spine)
  - name: cervical_spine
    type: {scheme: SCT, value: "122494005", meaning: Cervical spine}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.CervicalSpine)
  - name: thoracic_spine
    type: {scheme: SCT, value: "122495006", meaning: Thoracic spine}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.ThoracicSpine)
  - name: lumbar_spine
    type: {scheme: SCT, value: "122496007", meaning: Lumbar spine}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.LumbarSpine)
  - name: vertebra
    synonyms: [vertebrae]
    type: {scheme: SCT, value: "51282000", meaning: Vertebra}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.Vertebra)
  - name: vertebra_C1
    synonyms: [C1, C1 vertebra, vertebrae C1, atlas]
    type: {scheme: SCT, value: "14806007", meaning: C1 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.C1Vertebra)
  - name: vertebra_C2
    synonyms: [C2, C2 vertebra, vertebrae C2, axis]
    type: {scheme: SCT, value: "39976000", meaning: C2 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.C2Vertebra)
  - name: vertebra_C3
    synonyms: [C3, C3 vertebra, vertebrae C3]
    type: {scheme: SCT, value: "113205007", meaning: C3 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.C3Vertebra)
  - name: vertebra_C4
    synonyms: [C4, C4 vertebra, vertebrae C4]
    type: {scheme: SCT, value: "5329002", meaning: C4 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.C4Vertebra)
  - name: vertebra_C5
    synonyms: [C5, C5 vertebra, vertebrae C5]
    type: {scheme: SCT, value: "36978003", meaning: C5 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.C5Vertebra)
  - name: vertebra_C6
    synonyms: [C6, C6 vertebra, vertebrae C6]
    type: {scheme: SCT, value: "36054005", meaning: C6 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.C6Vertebra)
  - name: vertebra_C7
    synonyms: [C7, C7 vertebra, vertebrae C7]
    type: {scheme: SCT, value: "87391001", meaning: C7 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.C7Vertebra)
  - name: vertebra_T1
    synonyms: [T1, T1 vertebra, vertebrae T1]
    type: {scheme: SCT, value: "64864005", meaning: T1 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.T1Vertebra)
  - name: vertebra_T2
    synonyms: [T2, T2 vertebra, vertebrae T2]
    type: {scheme: SCT, value: "53733008", meaning: T2 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.T2Vertebra)
  - name: vertebra_T3
    synonyms: [T3, T3 vertebra, vertebrae T3]
    type: {scheme: SCT, value: "1626008", meaning: T3 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.T3Vertebra)
  - name: vertebra_T4
    synonyms: [T4, T4 vertebra, vertebrae T4]
    type: {scheme: SCT, value: "73071006", meaning: T4 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.T4Vertebra)
  - name: vertebra_T5
    synonyms: [T5, T5 vertebra, vertebrae T5]
    type: {scheme: SCT, value: "56401006", meaning: T5 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.T5Vertebra)
  - name: vertebra_T6
    synonyms: [T6, T6 vertebra, vertebrae T6]
    type: {scheme: SCT, value: "45296009", meaning: T6 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.T6Vertebra)
  - name: vertebra_T7
    synonyms: [T7, T7 vertebra, vertebrae T7]
    type: {scheme: SCT, value: "62487009", meaning: T7 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.T7Vertebra)
  - name: vertebra_T8
    synonyms: [T8, T8 vertebra, vertebrae T8]
    type: {scheme: SCT, value: "11068009", meaning: T8 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.T8Vertebra)
  - name: vertebra_T9
    synonyms: [T9, T9 vertebra, vertebrae T9]
    type: {scheme: SCT, value: "82687006", meaning: T9 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.T9Vertebra)
  - name: vertebra_T10
    synonyms: [T10, T10 vertebra, vertebrae T10]
    type: {scheme: SCT, value: "7610001", meaning: T10 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.T10Vertebra)
  - name: vertebra_T11
    synonyms: [T11, T11 vertebra, vertebrae T11]
    type: {scheme: SCT, value: "12989004", meaning: T11 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.T11Vertebra)
  - name: vertebra_T12
    synonyms: [T12, T12 vertebra, vertebrae T12]
    type: {scheme: SCT, value: "23215003", meaning: T12 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.T12Vertebra)
  - name: vertebra_L1
    synonyms: [L1, L1 vertebra, vertebrae L1]
    type: {scheme: SCT, value: "66794005", meaning: L1 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.L1Vertebra)
  - name: vertebra_L2
    synonyms: [L2, L2 vertebra, vertebrae L2]
    type: {scheme: SCT, value: "14293000", meaning: L2 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.L2Vertebra)
  - name: vertebra_L3
    synonyms: [L3, L3 vertebra, vertebrae L3]
    type: {scheme: SCT, value: "36470004", meaning: L3 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.L3Vertebra)
  - name: vertebra_L4
    synonyms: [L4, L4 vertebra, vertebrae L4]
    type: {scheme: SCT, value: "11994002", meaning: L4 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.L4Vertebra)
  - name: vertebra_L5
    synonyms: [L5, L5 vertebra, vertebrae L5]
    type: {scheme: SCT, value: "49668003", meaning: L5 vertebra}
    source: DICOM PS3.16 CID 7603 Vertebra (pydicom codes.SCT.L5Vertebra)
  - name: sacrum
    type: {scheme: SCT, value: "54735007", meaning: Sacrum}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.Sacrum)
  - name: coccyx
    type: {scheme: SCT, value: "64688005", meaning: Coccyx}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.Coccyx)
  - name: aorta
    type: {scheme: SCT, value: "15825003", meaning: Aorta}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.Aorta)
  - name: thoracic_aorta
    type: {scheme: SCT, value: "113262008", meaning: Thoracic aorta}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.ThoracicAorta)
  - name: aortic_arch
    type: {scheme: SCT, value: "57034009", meaning: Aortic arch}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.AorticArch)
  - name: abdominal_aorta
    type: {scheme: SCT, value: "7832008", meaning: Abdominal aorta}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.AbdominalAorta)
  - name: inferior_vena_cava
    synonyms: [IVC]
    type: {scheme: SCT, value: "64131007", meaning: Inferior vena cava}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.InferiorVenaCava)
  - name: superior_vena_cava
    synonyms: [SVC]
    type: {scheme: SCT, value: "48345005", meaning: Superior vena cava}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.SuperiorVenaCava)
  - name: common_iliac_artery
    type: {scheme: SCT, value: "73634005", meaning: Common iliac artery}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.CommonIliacArtery)
  - name: esophagus
    synonyms: [oesophagus]
    type: {scheme: SCT, value: "32849002", meaning: Esophagus}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.Esophagus)
  - name: trachea
    type: {scheme: SCT, value: "44567001", meaning: Trachea}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.Trachea)
  - name: lung
    type: {scheme: SCT, value: "39607008", meaning: Lung}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.Lung)
  - name: sympathetic_trunk
    type: {scheme: SCT, value: "44909008", meaning: Sympathetic trunk}
    source: DICOM PS3.16 CID 7151 Segmentation Property Type (pydicom codes.SCT.SympatheticTrunk)
