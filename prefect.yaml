# Prefect deployments of this project. `actloc server start` (or `make up`) creates the process work pool,
# runs `prefect deploy --all` from this folder and starts a worker. Without a pull section, `prefect deploy`
# records this folder as the working directory, so flow runs execute here and the default dataset root
# `data/dataset` lands here.
name: actloc
prefect-version: 3.9.4

build: null
push: null

deployments:
  - name: default
    description: >-
      Build a dataset version from the embedded procedural scenes (4 four-room homes with a corridor, 6 waypoints each).
      Bigger: --param scenes=40 --param waypoints=40.
    entrypoint: flows.build.build_dataset
    tags: [dataset]
    parameters: {}
    work_pool:
      name: actloc-process

  - name: benchmark
    description: >-
      Build the benchmark dataset (flows/presets.py "benchmark": 26 procedural four-room homes x 42 waypoints, sparsity
      0/30/60/90, 10 train / 10 val / 6 sealed test homes, held out by seed) into data/benchmark; resumes when rerun.
      The sealed split alone is `actloc benchmark --only build-heldout` (version heldout).
    entrypoint: flows.build.build_dataset
    tags: [dataset, benchmark]
    parameters:
      preset: benchmark
    work_pool:
      name: actloc-process

  - name: from-meshes
    description: >-
      Build a dataset version from your meshes (glb/gltf/obj/ply): --param meshes='data/meshes/**/*.glb'
      (a folder or a glob), with up (auto|y|z|...) and unit_scale (0.01 for cm) for the files' conventions.
    entrypoint: flows.build.build_dataset
    tags: [dataset]
    parameters:
      meshes: data/meshes
    work_pool:
      name: actloc-process

  - name: default
    description: >-
      Train ActLoc on a dataset version into the model registry (models/): --param version=default
      --param settings='{"size": "full", "epochs": 40}' (model.train.TrainConfig fields over the preset's); resume an interrupted run with --param resume=true.
    entrypoint: flows.train.train_model
    tags: [model]
    parameters: {}
    work_pool:
      name: actloc-process

  - name: nightly
    description: >-
      Evaluate the newest model of the registry on the newest dataset version against LWL, FIF,
      max-visibility and random; writes reports/<version>/<time>/ and flags regressions against the
      previous report of that version. Parameters model and version also take a checkpoint / a name.
    entrypoint: flows.evaluate.evaluate_model
    tags: [evaluation]
    parameters:
      model: latest
      version: latest
    schedules:
      - cron: "0 3 * * *"
        timezone: UTC
        active: true
    work_pool:
      name: actloc-process
