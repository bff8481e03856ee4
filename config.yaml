# hifihead workflow configuration (schema: data_schema/config.schema.json).
# Paths are relative to the folder snakemake runs in (the repository root).

# Every artefact of a capture goes under RESULTS/<capture name>/<stage>/.
results: results

model:
  # ICT-FaceKit source: a checkout, its FaceXModel/ folder or an archive. "auto" looks at
  # $HIFIHEAD_ICT_FACEKIT, ../shared/data/ict-facekit/, then data/downloads/ (./run.sh setup
  # downloads the tested revision there).
  ict_source: auto
  # Where the imported model package is written.
  package: models/ict

# Captures to process: name -> input files and how to read them.
captures:
  # Until the simulated demo capture exists: real iPhone portrait stills (front and chin up).
  demo:
    source:
      - ../shared/data/iphone-portrait-depth/heic_face_data.heic
      - ../shared/data/iphone-portrait-depth/heic_depth_data.heic
    format: auto      # auto | record3d | portrait | hifi3dface-folder | rgbd-folder
    rotate: auto      # auto | 0 | 90 | 180 | 270 (degrees clockwise that turn frames upright)
