"""The built-in synthetic category: a procedural bird, a symmetric morphable model, textures, cameras, backgrounds.

:func:`make_collection` (``scripts/make_synthetic.py``) writes a folder-layout collection with full ground truth
(the embedded demo, issue 2):

* ``images/<id>.png`` non-square renders on cluttered backgrounds, ``masks/<id>.png`` (255 object / 0),
* ``template.obj`` the undeformed template the fitter starts from; its ``vt`` are the spherical UV map
  (``template.mtl`` / ``template.png``, a neutral grey texture, come with it),
* ``cameras.json`` ground-truth :class:`deformable.cameras.PixelCamera` s of the original images,
* ``splits.json`` (the last ``n_test`` ids are the test split),
* ``gt/<id>.obj`` each instance's mesh (template vertex order and faces, template frame), ``gt/<id>_uv.png`` its
  UV texture (deformable/uv.py layout), ``gt/morphable.npz`` the shape space (mean, basis, coefficients, sphere),
* ``keypoints.json`` 12 template vertices (:func:`keypoint_vertices`, listed in ``meta.json``) projected with
  each instance's camera, visible where not occluded (fitter/inputs/keypoints.py format),
* ``meta.json`` the generator settings and per-instance ground truth, ``README.md``, ``contact_sheet.png``.

The pieces: a smooth union of signed-distance primitives (body, head, beak, tail) meshed by marching cubes and
homogenised by :func:`deformable.template.load_template`; a linear shape space of part-size modes and smooth
random fields, symmetric through the template's :class:`deformable.symmetry.Symmetry`; textures painted as
functions of the surface point (affine in a per-instance palette drawn from a low-rank colour space); cameras
from a realistic distribution or real CUB SfM rotations; the soft rasteriser at sigma -> 0 with back faces culled.

Everything lives in the object frame of CMR's SfM (deformable/cameras.py): +X the bird's left, +Y towards the tail,
+Z up, head at -Y, bilateral plane x = 0. All randomness comes from ``numpy.random.SeedSequence(seed)``: the model
(basis, palette) from child ``(0,)``, instance ``i`` from child ``(1, i)``, so instance ``i`` does not depend on ``n``.

The package is cut by concept: :mod:`.shape_space`, :mod:`.cameras`, :mod:`.appearance`, :mod:`.writer`
(and :mod:`.category_suite`, the category suite's generator).
"""
from fitter.synthetic.appearance import (  # noqa: F401
    EYE_CENTRE,  # noqa: F401
    REGIONS,
    Palette,
    build_palette,
    paint_bird,
    paint_generic,
    random_background,
    surface_points_of_directions,
)
from fitter.synthetic.cameras import (  # noqa: F401
    CameraDistribution,
    fit_camera_to_image,
    read_sfm_rotations,
    sample_image_size,
    sample_rotations,
)
from fitter.synthetic.shape_space import (  # noqa: F401
    BIRD_PARTS,
    BirdPart,
    SyntheticShapeModel,
    bird_mesh,
    bird_part_distances,
    bird_part_modes,
    bird_sdf,
    build_morphable_model,
    ellipsoid_sdf,
    round_cone_sdf,
    smooth_random_fields,
    smooth_union,
)
from fitter.synthetic.writer import (  # noqa: F401
    N_KEYPOINTS,  # noqa: F401
    Instance,
    SyntheticCategory,
    SyntheticConfig,
    affine_paint_basis,
    build_category,
    contact_sheet,
    make_collection,
    render_instances,
    sample_instance,
)

__all__ = [
    "BirdPart",
    "BIRD_PARTS",
    "ellipsoid_sdf",
    "round_cone_sdf",
    "smooth_union",
    "bird_part_distances",
    "bird_sdf",
    "bird_mesh",
    "CameraDistribution",
    "sample_image_size",
    "sample_rotations",
    "read_sfm_rotations",
    "fit_camera_to_image",
    "random_background",
    "SyntheticShapeModel",
    "build_morphable_model",
    "Palette",
    "build_palette",
    "paint_generic",
    "surface_points_of_directions",
    "SyntheticConfig",
    "SyntheticCategory",
    "Instance",
    "build_category",
    "sample_instance",
    "render_instances",
    "affine_paint_basis",
    "smooth_random_fields",
    "bird_part_modes",
    "paint_bird",
    "REGIONS",
    "make_collection",
    "contact_sheet",
    "EYE_CENTRE",
    "N_KEYPOINTS",
]
