"""A problem zoo: generators for standard POMDPs and MOMDPs, each a validated model.

    tiger(offset=0)                 Tiger.pomdp (offset added to every reward)
    cost_ring(S, step_cost)         a ring whose every step costs ~1 (values far below 0)
    rocksample(n, k)                RockSample_n_k.pomdp (zmdp form, flat, S = n^2 2^k + 1)
    rocksample_momdp(n, k)          RockSample_n_k.pomdpx (APPL form, x = robot cell observed)
    tag(), tag_momdp()              TagAvoid.pomdp / TagAvoid.pomdpx
    hallway(1), hallway(2)          maze navigation in the sizes of Hallway / Hallway2
    route_classification(K, r)      paper 1's task with a synthetic image model
    benchmark(name)                 the zoo model standing in for a file of ../shared/benchmarks
    write_benchmark(name, dir)      ... written there under the same file name

docs/testing.md says which generator matches which file, and how closely.
"""
from avr.problems.benchmarks import BENCHMARK_FILES, benchmark, write_benchmark
from avr.problems.classic import cost_ring, tiger
from avr.problems.maze import hallway, maze
from avr.problems.rocksample import rocksample, rocksample_momdp
from avr.problems.routes import route_classification
from avr.problems.tag import tag, tag_momdp

__all__ = ["BENCHMARK_FILES", "benchmark", "cost_ring", "hallway", "maze", "rocksample",
           "rocksample_momdp", "route_classification", "tag", "tag_momdp", "tiger",
           "write_benchmark"]
