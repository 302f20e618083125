"""``python -m benchmarks``: the project's main job.

Until the side-by-side suite lands (issue 7) this runs the quick demo of
:mod:`benchmarks.demo`.
"""

from .demo import main

main()
