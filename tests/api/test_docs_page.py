"""The interactive docs page works offline: every asset it names is served by the app."""

import re


def test_docs_page_loads_swagger_ui_from_the_app_itself(client):
    page = client.get("/docs")
    assert page.status_code == 200
    assets = re.findall(r"""(?:src|href)=['"]([^'"]+)['"]""", page.text)
    assert len(assets) >= 3 and all(a.startswith("/") for a in assets), assets
    for asset in assets:
        assert client.get(asset).status_code == 200, asset
    assert "SwaggerUIBundle" in page.text
    assert client.get("/openapi.json").status_code == 200


def test_every_route_is_registered_once(app):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # FastAPI warns of an operation id seen twice
        app.openapi()


def test_the_labels_body_is_documented_inline(app):
    body = app.openapi()["paths"]["/api/v1/assignments/{assignment_id}/labels"]["post"][
        "requestBody"
    ]
    schema = body["content"]["application/json"]["schema"]
    assert body["required"] and "$ref" not in str(schema)
    label = schema["properties"]["labels"]["items"]
    # API.md's two fields, plus the optional "I can't tell" flag (recorded, not charged)
    assert set(label["properties"]) == {"frame_id", "control", "unsure"}
    assert set(label["required"]) == {"frame_id", "control"}
