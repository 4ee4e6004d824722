//! Logging in and out. The login form has its own CSRF token (a random cookie echoed in the
//! form), so another site cannot log a browser into an account of its choosing.

use axum::Form;
use axum::extract::{Query, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Redirect, Response};
use axum_extra::extract::CookieJar;
use axum_extra::extract::cookie::{Cookie, SameSite};
use maud::{Markup, html};
use serde::Deserialize;

use super::layout::page;
use super::{WebError, WebUser, safe_next};
use crate::auth::{SESSION_COOKIE, log_in, log_out, new_token};
use crate::http::ApiError;
use crate::http::ClientAddr;
use crate::http::detached;
use crate::state::AppState;

const LOGIN_CSRF_COOKIE: &str = "bloodscan_login";

/// Where to go after logging in.
#[derive(Debug, Default, Deserialize)]
#[serde(default)]
pub struct NextQuery {
    next: String,
}

/// What the login form sends.
#[derive(Debug, Default, Deserialize)]
#[serde(default)]
pub struct LoginForm {
    username: String,
    password: String,
    csrf: String,
    next: String,
}

/// A cookie only this site's pages send and no script reads. No Max-Age: it ends with the
/// browser (a shared clinic tablet), while the server ends the session itself after 12 h.
fn cookie<'a>(state: &AppState, name: &'a str, value: String) -> Cookie<'a> {
    Cookie::build((name, value))
        .http_only(true)
        .same_site(SameSite::Strict)
        .path("/")
        .secure(state.config.secure_cookies)
        .build()
}

fn login_page(next: &str, csrf: &str, username: &str, error: Option<&str>) -> Markup {
    page(
        "Log in",
        None,
        html! {
            form.card.login method="post" action="/login" {
                input type="hidden" name="csrf" value=(csrf);
                input type="hidden" name="next" value=(next);
                @if let Some(e) = error { p.error-message role="alert" #login-error { (e) } }
                div.field {
                    label for="username" { "User name" }
                    input #username name="username" type="text" autocomplete="username" required
                        value=(username) autofocus[username.is_empty()];
                }
                div.field {
                    label for="password" { "Password" }
                    input #password name="password" type="password" autocomplete="current-password" required
                        autofocus[!username.is_empty()];
                }
                button.primary type="submit" { "Log in" }
            }
        },
    )
}

/// The login form (or straight on, for someone already logged in).
pub async fn form(
    State(state): State<AppState>,
    jar: CookieJar,
    Query(query): Query<NextQuery>,
) -> Response {
    let next = safe_next(&query.next).to_owned();
    if let Some(token) = jar.get(SESSION_COOKIE).map(|c| c.value().to_owned())
        && crate::auth::user_for_token(&state, &token).await.is_ok()
    {
        return Redirect::to(&next).into_response();
    }
    let csrf = jar
        .get(LOGIN_CSRF_COOKIE)
        .map(|c| c.value().to_owned())
        .filter(|v| v.len() >= 32)
        .unwrap_or_else(|| new_token(""));
    let jar = jar.add(cookie(&state, LOGIN_CSRF_COOKIE, csrf.clone()));
    (jar, login_page(&next, &csrf, "", None)).into_response()
}

/// Checks the credentials; on success sets the session cookie and goes on to `next`.
pub async fn submit(
    State(state): State<AppState>,
    ClientAddr(address): ClientAddr,
    jar: CookieJar,
    Form(form): Form<LoginForm>,
) -> Response {
    let next = safe_next(&form.next).to_owned();
    let expected = jar.get(LOGIN_CSRF_COOKIE).map(|c| c.value().to_owned());
    if expected.is_none() || expected.as_deref() != Some(form.csrf.as_str()) {
        let csrf = new_token("");
        let jar = jar.add(cookie(&state, LOGIN_CSRF_COOKIE, csrf.clone()));
        let message = "The login form had expired; please log in again.";
        return (
            StatusCode::FORBIDDEN,
            jar,
            login_page(&next, &csrf, &form.username, Some(message)),
        )
            .into_response();
    }
    let result = {
        let state = state.clone();
        let (username, password) = (form.username.clone(), form.password.clone());
        // On its own task: a client that hangs up cannot cut the session insert short.
        detached(async move { log_in(&state, &username, &password, address.as_deref()).await })
            .await
    };
    match result {
        Ok(session) => {
            let jar = jar
                .remove(Cookie::build(LOGIN_CSRF_COOKIE).path("/"))
                .add(cookie(&state, SESSION_COOKIE, session.token));
            (jar, Redirect::to(&next)).into_response()
        }
        Err(e @ (ApiError::Unauthorized(_) | ApiError::TooManyRequests { .. })) => {
            let (status, _) = e.status_code();
            (
                status,
                login_page(&next, &form.csrf, &form.username, Some(&e.to_string())),
            )
                .into_response()
        }
        Err(e) => WebError(e).into_response(),
    }
}

/// What the log-out form sends.
#[derive(Debug, Default, Deserialize)]
#[serde(default)]
pub struct LogoutForm {
    csrf: String,
}

/// Ends the session and clears its cookie.
pub async fn logout(
    State(state): State<AppState>,
    user: WebUser,
    jar: CookieJar,
    Form(form): Form<LogoutForm>,
) -> Result<Response, WebError> {
    user.check_csrf(&form.csrf)?;
    if let Some(token) = jar.get(SESSION_COOKIE).map(|c| c.value().to_owned()) {
        log_out(&state, &token).await?;
    }
    let jar = jar.remove(Cookie::build(SESSION_COOKIE).path("/"));
    Ok((jar, Redirect::to("/login")).into_response())
}
