# score: the fitted face against the ground truth of a simulated capture (captures.NAME.truth
# in config.yaml), NoW-style, before and after rigid ICP (hifihead score geometry).


rule score_geometry:
    input:
        fit=rules.optimize.output.fit,
        truth=capture_truth,
    output:
        score=directory(f"{RESULTS}/{{capture}}/score"),
    params:
        hifihead=HIFIHEAD,
    log:
        f"logs/{{capture}}/score.log",
    threads: 1
    resources:
        mem_mb=2000,
        runtime=10,
    conda:
        "../envs/hifihead.yaml"
    shell:
        "{params.hifihead} score geometry {input.fit:q}/mesh_front.ply --truth {input.truth:q} "
        "--out {output.score:q} > {log:q} 2>&1"
