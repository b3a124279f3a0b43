"""What commands write: output folders and their rules (:mod:`.outdir`), atomic writes
(:mod:`.io`), Parquet tables with units (:mod:`.tables`), figures (:mod:`.plots`), reports
(:mod:`.report`) and animations (:mod:`.animate`).
"""
