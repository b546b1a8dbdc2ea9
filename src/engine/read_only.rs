//! `sql` runs queries only. A statement that writes (COPY, INSERT, CREATE,
//! SET, ...) could replace a recording, or add a file to the dataset that
//! the next nightly job reads as a recording; so the parsed statement is
//! checked before anything is planned ([`parse_query`]), and DataFusion's
//! own check of the plan (`SQLOptions`: no DDL, no DML, no statements)
//! stops what the parsed check does not know of before it runs ([`plan`]).

use super::EngineError;
use datafusion::dataframe::DataFrame;
use datafusion::error::DataFusionError;
use datafusion::execution::context::SQLOptions;
use datafusion::prelude::{SessionConfig, SessionContext};
use datafusion::sql::parser::{DFParserBuilder, Statement as DfStatement};
use datafusion::sql::sqlparser::ast::{Query, SetExpr, Statement};
use datafusion::sql::sqlparser::dialect::dialect_from_str;

/// The statements that run: queries and what only describes.
pub const QUERIES: &str = "SELECT, WITH, EXPLAIN, SHOW, DESCRIBE";

/// Why a statement is not run (a usage error: nothing was read).
#[derive(Debug, thiserror::Error)]
pub enum NotAQuery {
    #[error("only queries run ({QUERIES}); {kind} is refused")]
    Writes { kind: String },
    #[error("{0} statements given; run one query at a time")]
    Several(usize),
    #[error("no query given")]
    Empty,
}

/// Parses `sql` as DataFusion's sessions do (their dialect, DataFusion's
/// own statements such as COPY included) and returns its one statement if
/// it only reads. Text that does not parse is DataFusion's error.
pub fn parse_query(sql: &str) -> Result<DfStatement, EngineError> {
    // both sessions (here and on a cluster) keep the default dialect
    let config = SessionConfig::new();
    let options = &config.options().sql_parser;
    let dialect = dialect_from_str(options.dialect)
        .ok_or_else(|| EngineError::Query(format!("unknown SQL dialect {}", options.dialect)))?;
    let mut statements = DFParserBuilder::new(sql)
        .with_dialect(dialect.as_ref())
        .with_recursion_limit(options.recursion_limit.get())
        .build()?
        .parse_statements()?;
    if let Some(kind) = statements.iter().find_map(df_writes) {
        return Err(NotAQuery::Writes { kind }.into());
    }
    match statements.len() {
        0 => Err(NotAQuery::Empty.into()),
        1 => Ok(statements.pop_front().expect("one statement")),
        n => Err(NotAQuery::Several(n).into()),
    }
}

/// Plans a statement of [`parse_query`] on `ctx`, refusing a plan that
/// would write (the second check: it sees what planning made of the text).
pub async fn plan(ctx: &SessionContext, statement: DfStatement) -> Result<DataFrame, EngineError> {
    let plan = ctx.state().statement_to_plan(statement).await?;
    SQLOptions::new()
        .with_allow_ddl(false)
        .with_allow_dml(false)
        .with_allow_statements(false)
        .verify_plan(&plan)
        .map_err(|e| NotAQuery::Writes {
            kind: match e {
                DataFusionError::Plan(what) => format!("a plan with {what}"),
                other => other.to_string(),
            },
        })?;
    Ok(ctx.execute_logical_plan(plan).await?)
}

/// The kind of a statement that writes; None for one that only reads.
fn df_writes(s: &DfStatement) -> Option<String> {
    match s {
        DfStatement::Statement(s) => writes(s),
        // EXPLAIN ANALYZE runs its statement
        DfStatement::Explain(e) => df_writes(&e.statement),
        DfStatement::CopyTo(_) => Some("COPY".into()),
        DfStatement::CreateExternalTable(_) => Some("CREATE EXTERNAL TABLE".into()),
        DfStatement::Reset(_) => Some("RESET".into()),
    }
}

fn writes(s: &Statement) -> Option<String> {
    match s {
        Statement::Query(q) => query_writes(q),
        Statement::Explain { statement, .. } => writes(statement),
        Statement::ExplainTable { .. }
        | Statement::ShowFunctions { .. }
        | Statement::ShowVariable { .. }
        | Statement::ShowStatus { .. }
        | Statement::ShowVariables { .. }
        | Statement::ShowCreate { .. }
        | Statement::ShowColumns { .. }
        | Statement::ShowCatalogs { .. }
        | Statement::ShowDatabases { .. }
        | Statement::ShowProcessList { .. }
        | Statement::ShowSchemas { .. }
        | Statement::ShowCharset(_)
        | Statement::ShowObjects(_)
        | Statement::ShowTables { .. }
        | Statement::ShowViews { .. }
        | Statement::ShowCollation { .. } => None,
        other => Some(kind(other)),
    }
}

/// A query writes through `SELECT ... INTO` or a data-modifying part
/// (`WITH x AS (INSERT ...)`), in its body or its common table expressions.
fn query_writes(q: &Query) -> Option<String> {
    q.with
        .iter()
        .flat_map(|w| &w.cte_tables)
        .find_map(|c| query_writes(&c.query))
        .or_else(|| body_writes(&q.body))
}

fn body_writes(body: &SetExpr) -> Option<String> {
    match body {
        SetExpr::Select(s) => s.into.as_ref().map(|_| "SELECT INTO".to_string()),
        SetExpr::Query(q) => query_writes(q),
        SetExpr::SetOperation { left, right, .. } => body_writes(left).or_else(|| body_writes(right)),
        SetExpr::Insert(s) | SetExpr::Update(s) | SetExpr::Delete(s) | SetExpr::Merge(s) => Some(kind(s)),
        SetExpr::Values(_) | SetExpr::Table(_) => None,
    }
}

/// A statement's kind from its variant's name, `CreateTable` as
/// `CREATE TABLE` (named the same whatever the user's text looks like).
fn kind(s: &Statement) -> String {
    let debug = format!("{s:?}");
    let mut out = String::new();
    let mut lower_before = false;
    for c in debug.chars().take_while(char::is_ascii_alphanumeric) {
        if c.is_ascii_uppercase() && lower_before {
            out.push(' ');
        }
        lower_before = c.is_ascii_lowercase();
        out.push(c.to_ascii_uppercase());
    }
    out
}
