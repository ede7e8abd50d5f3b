"""The one camera struct: every stage reads the views through the same upload."""

import numpy as np

from volrecon.device import resolve_device
from volrecon.resident import camera_records, upload_views
from volrecon.synthetic import make_scene

from ..conftest import HOST


def test_camera_fields_agree_with_the_view_set(device):
    views = make_scene("cup", views=5, size=(64, 48), device=HOST)
    cams = camera_records(views)
    np.testing.assert_allclose(cams["proj"][:, :3], views.projection_matrices(), rtol=1e-6)
    np.testing.assert_allclose(cams["centre"], views.camera_centers(), rtol=1e-6, atol=1e-6)
    # A pixel's ray from the centre projects back onto that pixel, at any depth.
    u, y, z = 17.5, 30.5, 2.5
    for v in range(len(views)):
        p = cams["centre"][v].astype(np.float64) + z * cams["rays"][v].astype(np.float64) @ np.array([u, y, 1.0])
        q = views.projection_matrices()[v] @ np.append(p, 1.0)
        np.testing.assert_allclose(q[:2] / q[2], [u, y], atol=1e-3)
    sizes = np.array(views.image_sizes)
    assert (cams["width"] == sizes[:, 0]).all() and (cams["height"] == sizes[:, 1]).all()
    assert cams["pixel_offset"].tolist() == np.concatenate([[0], np.cumsum(sizes.prod(axis=1))[:-1]]).tolist()
    dv = upload_views(views, resolve_device(device))
    assert upload_views(views, resolve_device(device)) is dv  # once per view set and device
    got = dv.cameras.numpy()
    for name in ("proj", "rays", "centre", "focal", "width", "height", "pixel_offset"):
        np.testing.assert_array_equal(got[name], cams[name])
    masks = dv.per_pixel(dv.masks.numpy())
    for m, want in zip(masks, views.masks):
        np.testing.assert_array_equal(m, want)
