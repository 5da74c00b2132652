"""The paper's two studies, each one command: `drivelab study speed` and `drivelab study delay`.

A study is a config (`study.config`) turned into a graph of steps (`study.graph.Step`: collect data in
virtual time, clean it, build datasets, train, evaluate off- and on-policy), each cached by the hash of its
inputs (`study.cache`), run by an executor (`study.executors`: local worker processes, or Ray tasks), and
written up as a report beside the paper's own tables (`study.report`). docs/studies.md is the user's guide.
"""
