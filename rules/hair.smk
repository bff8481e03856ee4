# Hair: the library of styles the project generates itself ('hifihead model build-hair' on
# the model's mean head) and, per capture, the style chosen and fitted from the selected
# views ('hifihead hair', on the completed head (= the rig's neutral) with optimize's poses and
# lighting, so that it runs beside the rig).
# config.yaml: hair. The export takes the hair as a separate mesh.

HAIR = config.get("hair", {}) or {}
HAIR_LIBRARY = HAIR.get("library", "models/hair")


rule hair_library:
    input:
        model=MODEL_DIR,
    output:
        library=directory(HAIR_LIBRARY),
    params:
        resolution=HAIR.get("resolution", 512),
        seed=HAIR.get("seed", 0),
        hifihead=HIFIHEAD,
    log:
        "logs/hair/hair_library.log",
    # 13 styles, ~1 s each; 0.5 GB
    threads: 1
    resources:
        mem_mb=1500,
        runtime=10,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} model build-hair --model {input.model:q} --out {output.library:q} "
        "--resolution {params.resolution} --seed {params.seed} > {log:q} 2>&1"


rule hair:
    input:
        views=rules.select_frames.output.views,
        # the completed head (= the rig's neutral.ply), so that hair runs beside the rig
        head=rules.complete_head.output.head,
        optimize=rules.optimize.output.fit,
        library=HAIR_LIBRARY,
        model=MODEL_DIR,
    output:
        hair=directory(f"{RESULTS}/{{capture}}/hair"),
    params:
        resolution=HAIR.get("resolution", 512),
        seed=HAIR.get("seed", 0),
        hifihead=HIFIHEAD,
    log:
        f"logs/{{capture}}/hair.log",
    # MediaPipe segmentation + one ray cast per view, then one style: ~10 s, 1 GB
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} hair {input.views:q} {input.head:q} --out {output.hair:q} --optimize {input.optimize:q} "
        "--library {input.library:q} --model {input.model:q} --resolution {params.resolution} "
        "--seed {params.seed} > {log:q} 2>&1"
