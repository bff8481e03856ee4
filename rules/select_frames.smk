# select-frames: the paper's two-stage frame selection -> front/left/right/up views.

import json


rule select_frames:
    input:
        capture=f"{RESULTS}/{{capture}}/capture",
        model=MODEL_DIR,
    output:
        views=directory(f"{RESULTS}/{{capture}}/views"),
    params:
        settings=lambda wc: json.dumps(config.get("select_frames", {})),
        hifihead=HIFIHEAD,
    log:
        f"logs/{{capture}}/select_frames.log",
    # landmark detection runs in 2 processes; ~10 s and well under 1 GB for a 240-frame
    # 640x480 capture (portrait stills: 12 MP colour, a few seconds)
    threads: 2
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} select-frames {input.capture:q} --out {output.views:q} --model {input.model:q} "
        "--settings-json {params.settings:q} --workers {threads} > {log:q} 2>&1"
