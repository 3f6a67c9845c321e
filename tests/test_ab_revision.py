"""benchmarks/ab_revision.py swaps a module of a git revision into the step: functions and the methods of classes."""


from repo_scripts import load_script

from mpsjax import multires


def _ab():
    return load_script("benchmarks", "ab_revision")


def test_a_revision_swap_replaces_the_methods_of_the_model_classes_and_restores_them():
    ab = _ab()
    rev = ab.load_revision("HEAD", "multires")
    refine, convert = multires.BorderMapping.refine, multires.convert
    from mpsjax import step  # imports `multires` as a module: its attribute is swapped too

    with ab.swapped("multires", rev):
        assert multires.BorderMapping.refine is rev.BorderMapping.refine  # the model's objects keep their class
        assert multires.BorderMapping.refine is not refine
        assert step.multires is rev
    assert multires.BorderMapping.refine is refine and multires.convert is convert
    assert step.multires is multires
