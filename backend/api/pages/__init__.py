"""The browser pages: `site` (sign-in, labelling, tutorial, history, the dashboard), `console`
(the admin console) and what they share (`rendering`). Their JSON endpoints are routers in
backend/api/routers/; backend/api/app.py adds every one by name."""
